"""``eha-hil scorecard``: a controller measured as a rig tests it (docs/scorecard.md).

:mod:`.corners` the plants and loops it is measured in, :mod:`.cases` what is measured in each,
:mod:`.limits` what a rig needs of the figures, :mod:`.card` all of them in a process pool.
"""
