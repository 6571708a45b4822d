"""Compare a figure of two source trees side by side: runs alternate, medians and their ratio.

On a shared VM the same code measures 59 or 92 us a cycle from one minute to the next, so a
before/after figure means something only when both run in the same minutes. This runs a
command under tree A and tree B in turn (A B, B A, A B, ...), reads the first number the
command prints on stdout, and reports both medians and the median of the paired ratios B/A.

Each run's working directory and ``PYTHONPATH`` are its tree (``python -m`` puts the working
directory first on ``sys.path``, so both are needed for the tree's code to be the one
imported). Make the base tree with ``git worktree add /tmp/base <rev>``.

``--python-a``/``--python-b`` run a command that starts with ``python`` under two interpreters
(each with the project's dependencies installed); the two trees may then be the same one:

    python tools/dev/ab_compare.py . . --python-a .venv/bin/python --python-b /tmp/deb/bin/python \
        --key lockstep_x_realtime -- python -m eha_hil.cli bench --quick --json

    python tools/dev/ab_compare.py /tmp/base . --runs 4 --key lockstep_x_realtime -- \
        eha-hil bench --quick --json
    python tools/dev/ab_compare.py /tmp/base . --runs 4 --wall -- eha-hil paper --out /tmp/p
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def figure(stdout: str, key: str | None) -> float:
    """The first number of the output, or with ``key`` (dotted) that field of its JSON."""
    if key is not None:
        value = json.loads(stdout)
        for part in key.split("."):
            value = value[part]
        return float(value)
    match = NUMBER.search(stdout)
    if match is None:
        raise ValueError(f"no number in the command's output: {stdout[:200]!r}")
    return float(match.group())


PYTHON_COMMAND = re.compile(r"python[0-9.]*")


def interpreter(path: str) -> str:
    """An interpreter given on the command line, as an absolute path (each run's working
    directory is its tree, so a relative one would be looked up there)."""
    found = shutil.which(path)
    if found is None:
        raise ValueError(f"{path!r} is not an executable interpreter")
    return os.path.abspath(found)


def with_interpreter(command: list[str], python: str | None) -> list[str]:
    """The command with its leading ``python`` replaced by ``python`` (None: as it is)."""
    if python is None:
        return command
    if not PYTHON_COMMAND.fullmatch(os.path.basename(command[0])):
        raise ValueError(f"--python-a/--python-b need a command that starts with python, "
                         f"got {command[0]!r} (eha-hil ...: python -m eha_hil.cli ...)")
    return [python, *command[1:]]


def run_once(tree: Path, command: list[str], key: str | None, wall: bool) -> float:
    env = dict(os.environ, PYTHONPATH=str(tree))
    t0 = time.perf_counter()
    p = subprocess.run(command, cwd=tree, env=env, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if p.returncode != 0:
        raise SystemExit(f"{tree}: {' '.join(command)} exited with {p.returncode}:\n"
                         f"{p.stderr[-2000:]}")
    return elapsed if wall else figure(p.stdout, key)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("tree_a", type=Path, help="the base tree")
    ap.add_argument("tree_b", type=Path, help="the tree compared with it")
    ap.add_argument("--runs", type=int, default=6, help="runs of each (default 6)")
    ap.add_argument("--key", help="a dotted field of the command's JSON output instead of "
                                  "its first number")
    ap.add_argument("--wall", action="store_true",
                    help="the command's wall time instead of a number it prints")
    ap.add_argument("--python-a", metavar="PATH", help="the interpreter of A's runs")
    ap.add_argument("--python-b", metavar="PATH", help="the interpreter of B's runs")
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        ap.parse_args(argv)             # --help, or what else is wrong with the arguments
        ap.error("give the command after --")
    cut = argv.index("--")
    args, command = ap.parse_args(argv[:cut]), argv[cut + 1:]
    if not command:
        ap.error("give the command after --")
    if args.runs < 1:
        ap.error("--runs must be >= 1")
    trees = (args.tree_a.resolve(), args.tree_b.resolve())
    for tree in trees:
        if not (tree / "eha_hil").is_dir():
            ap.error(f"{tree} is not a source tree of eha-hil (no eha_hil/ in it)")
    try:
        pythons = [None if p is None else interpreter(p) for p in (args.python_a, args.python_b)]
        commands = tuple(with_interpreter(command, p) for p in pythons)
    except ValueError as err:
        ap.error(str(err))
    got: tuple[list[float], list[float]] = ([], [])
    for i in range(args.runs):
        order = (0, 1) if i % 2 == 0 else (1, 0)
        for which in order:
            got[which].append(run_once(trees[which], commands[which], args.key, args.wall))
        sys.stderr.write(f"\r{i + 1}/{args.runs}")
    sys.stderr.write("\n")
    a, b = got
    ratios = [y / x for x, y in zip(a, b)]
    names = [f"{tree}" + (f" ({cmd[0]})" if python else "")
             for tree, cmd, python in zip(trees, commands, pythons)]
    print(f"A {names[0]}: " + " ".join(f"{x:.4g}" for x in a))
    print(f"B {names[1]}: " + " ".join(f"{x:.4g}" for x in b))
    print(f"median A {statistics.median(a):.4g}, B {statistics.median(b):.4g}, "
          f"median of B/A {statistics.median(ratios):.3f} ({args.runs} alternating pairs)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
