"""Benchmark: what a ``radtri`` process costs besides its work (issue 21f).

Each command runs as a fresh ``python -m pipeline`` process in this tree and in a
baseline tree (``--baseline DIR``, e.g. ``git worktree add --detach /tmp/base main``),
alternating (the order swapped every round); CPU is the child's user + sys time
(``getrusage(RUSAGE_CHILDREN)``), wall its elapsed time; medians of ``--rounds``.

    python scripts/bench_startup.py --baseline /tmp/base            # 5 rounds
    python scripts/bench_startup.py --baseline /tmp/base --only "cached rerun"

The commands, on the bundled strip (``fixtures/nominal/scans``): a fully cached rerun
(each tree's results folder is made once first, by a whole run), ``--only fiducials``
from that cache, ``--only fiducials --no-cache`` (stage 1 from scratch, ``--fresh``),
three usage errors (``--device cuda`` where no GPU is; a SCANS_DIR that is no folder;
``--export dxf``), ``--help``, and a folder that is not a project. Read the ratios:
the shared machine's load inflates both trees alike.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SCANS = "fixtures/nominal/scans"


def commands(work: Path, tree: str, fresh: bool) -> dict[str, list[str]]:
    """The argument lists of each command for ``tree`` ('base' or 'new'), outputs under ``work``."""
    out, fid = str(work / tree / "out"), str(work / tree / "fid")
    (work / "not-a-project").mkdir(exist_ok=True)
    (work / "not-a-project" / "readme.txt").write_text("no camera.json here\n")
    cmds = {
        "cached rerun": ["run", SCANS, "--out", out, "-q"],
        "--only fiducials (cached)": ["run", SCANS, "--out", fid, "--only", "fiducials", "-q"],
        "--device cuda (usage error)": ["run", SCANS, "--out", str(work / tree / "cuda"), "--device", "cuda", "-q"],
        "no such folder (usage error)": ["run", str(work / "nowhere"), "--out", str(work / tree / "nd"), "-q"],
        "--export dxf (usage error)": ["run", SCANS, "--out", str(work / tree / "ex"), "--export", "dxf"],
        "--help": ["--help"],
        "not a project": ["run", str(work / "not-a-project"), "--out", str(work / tree / "np"), "-q"],
    }
    if fresh:
        cmds["--only fiducials --no-cache"] = ["run", SCANS, "--out", str(work / tree / "fresh"),
                                               "--only", "fiducials", "--no-cache", "-q"]
    return cmds


def timed(tree: Path, args: list[str]) -> tuple[float, float, int]:
    """CPU (user + sys) and wall seconds of ``python -m pipeline ARGS`` run in ``tree``, and its status."""
    env = dict(os.environ, PYTHONPATH=str(tree))
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pipeline", *args], cwd=tree, env=env,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), wall, proc.returncode


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--baseline", type=Path, required=True, help="a checkout of the code to compare with")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--fresh", action="store_true", help="also stage 1 from scratch (--only fiducials --no-cache)")
    ap.add_argument("--only", action="append", help="only this command (repeatable)")
    args = ap.parse_args()
    trees = {"base": args.baseline.resolve(), "new": ROOT}
    with tempfile.TemporaryDirectory(prefix="bench-startup-") as tmp:
        work = Path(tmp)
        for name, tree in trees.items():          # the caches the reruns are served from
            for key in ("cached rerun", "--only fiducials (cached)"):
                cpu, wall, rc = timed(tree, commands(work, name, args.fresh)[key])
                if rc != 0:
                    print(f"{name}: the first run of {key!r} failed ({rc})", file=sys.stderr)
                    return 1
        res: dict[str, dict[str, list]] = {}
        for r in range(args.rounds):
            for key in commands(work, "base", args.fresh):
                if args.only and key not in args.only:
                    continue
                for name in (("base", "new") if r % 2 == 0 else ("new", "base")):
                    res.setdefault(key, {}).setdefault(name, []).append(
                        timed(trees[name], commands(work, name, args.fresh)[key]))
            print(f"round {r + 1} of {args.rounds}, load {os.getloadavg()[0]:.1f}", flush=True)
    for key, d in res.items():
        cpu = {n: statistics.median(c for c, _, _ in v) for n, v in d.items()}
        wall = {n: statistics.median(w for _, w, _ in v) for n, v in d.items()}
        print(f"{key:30s} exit {d['base'][0][2]}/{d['new'][0][2]}  CPU base {cpu['base']:.2f} s, "
              f"new {cpu['new']:.2f} s ({cpu['new'] / cpu['base']:.2f}x)  wall base {wall['base']:.2f} s, "
              f"new {wall['new']:.2f} s ({wall['new'] / wall['base']:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
