"""Campaigns: plant and controller parameters sampled (Monte Carlo, grid, or both) across
scenarios, each sample run on the offline loop or in lock-step, the rows to Parquet and a
summary of percentiles, failures and the worst runs (docs/campaign.md).

- :mod:`.spec` and :mod:`.distributions`: the campaign file, parsed and checked (pure);
- :mod:`.sampling`: a sample's values from the seed and its index alone (pure);
- :mod:`.runs`: a sample applied to the nominal rig, one run, its row;
- :mod:`.executors`: this process, a process pool or a Dask cluster;
- :mod:`.results`: the Parquet file and the summary.
"""
