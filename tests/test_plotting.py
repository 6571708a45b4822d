"""Long traces are drawn from their M4 aggregate: the same pixels, a fraction of the points;
`eha-hil plot` of a record, of this version and of an older one."""

import csv

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from eha_hil.cli import main  # noqa: E402
from eha_hil.gateway.config import GatewayConfig  # noqa: E402
from eha_hil.records import plotting  # noqa: E402
from eha_hil.records.sink import RecordSink  # noqa: E402
from eha_hil.runs.lockstep import run_lockstep  # noqa: E402
from sim_target.node import DriveConfig  # noqa: E402
from sim_target.plant import PlantConfig  # noqa: E402


def _pixels(draw) -> np.ndarray:
    fig, ax = plt.subplots(figsize=(9, 3), dpi=110)
    line = draw(ax)
    ax.set_xlim(0.0, 10.0)
    ax.set_ylim(-1.5, 1.5)
    fig.canvas.draw()
    pixels = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(int)
    plt.close(fig)
    return pixels, line


def test_a_long_trace_draws_the_same_pixels_from_a_fraction_of_its_points():
    t = np.arange(1_000_000) / 1e5
    rng = np.random.default_rng(1)
    # a 0.5 Hz sine with noise and one spike of a single sample: the spike must stay
    y = np.sin(np.pi * t) + rng.normal(0.0, 0.05, t.size)
    y[654_321] = 1.4
    full, _ = _pixels(lambda ax: ax.plot(t, y, lw=1))
    thin, lines = _pixels(lambda ax: plotting._line(ax, t, y, lw=1))
    drawn = lines[0].get_xdata().size
    assert drawn <= 4 * plotting.LINE_COLUMNS + 4 and drawn < t.size / 100
    differ = np.any(np.abs(full - thin) > 64, axis=-1)
    # anti-aliasing at the edges of the band aside, the same pixels
    assert differ.mean() < 0.002, differ.mean()
    column = int(round(full.shape[1] * (0.125 + 0.775 * 6.54321 / 10.0)))   # the spike's
    assert differ[:, column - 3:column + 4].sum() < 10


def test_a_short_trace_is_drawn_as_it_is():
    t = np.linspace(0.0, 10.0, 1000)
    _, lines = _pixels(lambda ax: plotting._line(ax, t, np.sin(t)))
    assert lines[0].get_xdata().size == 1000


def test_a_long_trace_with_gaps_is_drawn_whole():
    """M4 around a NaN keeps only the bin's ends: a trace of sparse gaps would nearly vanish."""
    t = np.arange(1_000_000) / 1e5
    y = np.sin(np.pi * t) + np.random.default_rng(2).normal(0.0, 0.05, t.size)
    y[::500] = np.nan
    _, lines = _pixels(lambda ax: plotting._line(ax, t, y, lw=1))
    assert lines[0].get_xdata().size == t.size


def test_plot_draws_a_record_whose_first_line_is_its_header_and_an_older_one(tmp_path):
    rec = tmp_path / "r.csv"
    run_lockstep(GatewayConfig(scenario="step"), PlantConfig.preset("realistic"), DriveConfig(),
                 1.5, record=RecordSink(rec))
    with open(rec, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 1500 and {"t", "y", "ref", "command", "state"} <= set(rows[0])
    # an older version's record: a "# ... units" line before the header
    old = tmp_path / "old.csv"
    old.write_text("# eha-hil cycle record; units: t=s y=m command=rad/s\n" + rec.read_text())
    for path in (rec, old):
        assert main(["plot", str(path)]) == 0
        png = path.with_suffix(".png")
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000
