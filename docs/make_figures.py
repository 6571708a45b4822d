"""The figures of the README's "Commissioning and watching a rig", regenerated:

    python docs/make_figures.py

Lock-step runs (deterministic, no hardware), made by the commands exactly as a user would run
them: `identify`, `step-test` and `sweep` against the simulated drive, then a record, the raw
frame log of the same run and two controllers overlaid, drawn by `eha-hil plot`. Writes small
PNGs next to this file.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eha_hil.cli import main  # noqa: E402

HERE = Path(__file__).resolve().parent


def run(*argv: str) -> None:
    code = main(list(argv))
    if code != 0:
        raise SystemExit(f"eha-hil {' '.join(argv)}: exit {code}")


def figures() -> None:
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        run("identify", "--demo", "--lockstep", "--noise", "2e-6", "--quiet",
            "--plot", str(HERE / "identify.png"))
        run("step-test", "--demo", "--lockstep", "--controller", "eso,pid", "--quiet",
            "--steps", "1:+5,3:-5,5:0", "--hold", "1.5", "--plot", str(HERE / "step-test.png"))
        run("sweep", "--demo", "--lockstep", "--from", "0.5", "--to", "40", "--quiet",
            "--plot", str(HERE / "sweep.png"))
        run("demo", "--lockstep", "--scenario", "step", "--duration", "10",
            "--inject", "crc@8.5,n=8", "--record", str(d / "step.csv"),
            "--log", str(d / "step.blf"))
        run("plot", str(d / "step.csv"), "-o", str(HERE / "plot-record.png"), "--force")
        run("plot", str(d / "step.blf"), "-o", str(HERE / "plot-framelog.png"), "--force")
        for controller in ("eso", "pid"):
            run("demo", "--lockstep", "--scenario", "sine", "--duration", "6",
                "--controller", controller, "--record", str(d / f"{controller}.parquet"))
        run("plot", "--controller-compare", str(d / "eso.parquet"), str(d / "pid.parquet"),
            "--from", "1", "--to", "6", "-o", str(HERE / "plot-compare.png"), "--force")
    for png in ("identify.png", "step-test.png", "sweep.png", "plot-record.png",
                "plot-framelog.png", "plot-compare.png"):
        shrink(HERE / png)


def shrink(path: Path) -> None:
    """A 64-colour palette: a third of the size, nothing visible lost on line plots."""
    from PIL import Image  # matplotlib's own dependency

    Image.open(path).convert("RGB").quantize(64).save(path, optimize=True)


if __name__ == "__main__":
    figures()
