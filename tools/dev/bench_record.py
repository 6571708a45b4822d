"""Memory of a long recorded run: RSS of `eha-hil demo --lockstep --record` over time, to show
that a record rotated into files keeps the process's memory flat however long it runs.

    python tools/dev/bench_record.py                   # 600 s simulated, Parquet, 5 MB files
    python tools/dev/bench_record.py --duration 120 --suffix .csv

Runs the command in a child process, samples its resident set (VmRSS, and the peak VmHWM) from
/proc every second, and at the end reads every record file back. Prints RSS after the first
minute of wall time and at the end, the simulated-to-wall speed, and the files.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))      # the repository's root

from eha_hil.records.sink import load_record  # noqa: E402


def status_kb(pid: int, key: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds")
    ap.add_argument("--suffix", default=".parquet", choices=(".parquet", ".csv"))
    ap.add_argument("--max-mb", type=float, default=5.0)
    ap.add_argument("--keep", type=int, default=1000, help="rotated files kept")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        rec = Path(d) / f"bench{args.suffix}"
        cmd = [sys.executable, "-m", "eha_hil.cli", "demo", "--lockstep", "--duration",
               str(args.duration), "--record", str(rec), "--record-max-mb", str(args.max_mb),
               "--record-keep", str(args.keep), "--json"]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
        samples = []                     # (wall s, rss kB, peak kB)
        while proc.poll() is None:
            rss, hwm = status_kb(proc.pid, "VmRSS"), status_kb(proc.pid, "VmHWM")
            if rss is not None:
                samples.append((time.monotonic() - t0, rss, hwm))
            time.sleep(1.0)
        out, _ = proc.communicate()
        wall = time.monotonic() - t0
        if proc.returncode != 0:
            print(f"run failed with exit {proc.returncode}", file=sys.stderr)
            return 1
        summary = json.loads(out)
        files = sorted(Path(d).glob(f"bench*{args.suffix}"))
        rows = sum(len(load_record(f)[0]["t"]) for f in files)
        sizes = [f.stat().st_size / 1e6 for f in files]
    at_1min = next((s for s in samples if s[0] >= 60.0), samples[-1])
    # the loop ends a few seconds before the process: the summary and the last conversion
    loop = [s for s in samples if 60.0 <= s[0] <= wall - 10.0] or samples[-1:]
    print(f"simulated {args.duration:g} s in {wall:.0f} s wall ({args.duration / wall:.1f}x real "
          f"time), {summary['cycles']} cycles")
    print(f"RSS after {at_1min[0]:.0f} s wall: {at_1min[1] / 1024:.1f} MB (peak so far "
          f"{at_1min[2] / 1024:.1f} MB)")
    print(f"RSS from then to 10 s before exit: min {min(s[1] for s in loop) / 1024:.1f} MB, "
          f"max {max(s[1] for s in loop) / 1024:.1f} MB, last {loop[-1][1] / 1024:.1f} MB "
          f"(peak so far {loop[-1][2] / 1024:.1f} MB)")
    print(f"peak at exit (summary of the run included): {samples[-1][2] / 1024:.1f} MB")
    for s in samples[::30]:
        print(f"  t = {s[0]:5.0f} s  RSS {s[1] / 1024:6.1f} MB  peak {s[2] / 1024:6.1f} MB")
    rec = summary["record"]
    print(f"{len(files)} files, all readable, {rows} rows in them (record says {rec['rows']} "
          f"written, {rec['segments_rotated']} rotations); largest {max(sizes):.2f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
