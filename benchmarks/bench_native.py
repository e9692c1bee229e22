"""The native kernel alone: record its calls in a PatchMatch run, then time two versions.

    python benchmarks/bench_native.py record -o /tmp/bench_pm --preset paper --calls /tmp/calls.pt
    python benchmarks/bench_native.py compare /tmp/calls.pt A/colmask/dense B/colmask/dense

``record`` runs ``bench_patchmatch.py``'s reference image once (photometric and geometric
pass, one thread) and keeps 13 of the calls of ``native.cost``: every fourth of the 40
around the middle of the run and of the last 12, with their sources. ``compare`` loads
``native.py`` (and the ``ncc.c`` beside it) from two folders, for instance two git
worktrees, calls both on each recorded batch in turn, and prints each one's sum over the
batches of its best of ``--repeat`` times, their ratio, and the largest difference between
their costs. Both versions must take the arguments of the version that recorded.
"""

from __future__ import annotations

import argparse
import importlib.util
import runpy
import sys
import time
from pathlib import Path

import torch


def record(args, rest: list[str]) -> int:
    from colmask.dense.patchmatch.kernels import native

    calls, init, cost = [], native.SourceViews.__init__, native.cost

    def keep_sources(self, views):
        init(self, views)
        self.sources = views

    def recording(views, *a, **k):
        calls.append((views.sources, a, k))
        return cost(views, *a, **k)

    native.SourceViews.__init__, native.cost = keep_sources, recording
    sys.argv = ["bench_patchmatch.py", *rest, "--repeat", "0", "--threads", "1"]
    try:
        runpy.run_path(str(Path(__file__).with_name("bench_patchmatch.py")), run_name="__main__")
    except SystemExit as done:  # its sys.exit(main())
        if done.code:
            return int(done.code)
    mid = len(calls) // 2
    kept = calls[max(0, mid - 20): mid + 20: 4] + calls[-12::4]
    torch.save(kept, args.calls)
    print(f"{len(kept)} of {len(calls)} calls in {args.calls}")
    return 0


def _load(name: str, folder: Path):
    spec = importlib.util.spec_from_file_location(name, folder / "native.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compare(args) -> int:
    torch.set_num_threads(1)
    versions = {"A": _load("native_a", args.a), "B": _load("native_b", args.b)}
    calls = torch.load(args.calls, weights_only=False)
    total, diff = dict.fromkeys(versions, 0.0), 0.0
    for sources, a, k in calls:
        views = {n: m.SourceViews(sources) for n, m in versions.items()}
        best, out = dict.fromkeys(versions, float("inf")), {}
        for _ in range(args.repeat):
            for n, m in versions.items():  # alternating: the machine's drift hits both alike
                start = time.perf_counter()
                out[n] = m.cost(views[n], *a, **k)
                best[n] = min(best[n], time.perf_counter() - start)
        for n in versions:
            total[n] += best[n]
        both = torch.isfinite(out["A"]) & torch.isfinite(out["B"])
        if bool((torch.isfinite(out["A"]) != torch.isfinite(out["B"])).any()):
            diff = float("inf")
        elif both.any():
            diff = max(diff, float((out["A"][both] - out["B"][both]).abs().max()))
    print(f"A {total['A']:.3f} s, B {total['B']:.3f} s over {len(calls)} calls: "
          f"B / A = {total['B'] / total['A']:.3f}; largest cost difference {diff:.2e}")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="record native.cost's calls (other options: "
                                        "bench_patchmatch.py's)")
    rec.add_argument("--calls", type=Path, required=True)
    cmp = sub.add_parser("compare", help="time two versions on recorded calls")
    cmp.add_argument("calls", type=Path)
    cmp.add_argument("a", type=Path, help="folder with native.py and ncc.c (version A)")
    cmp.add_argument("b", type=Path, help="the same for version B")
    cmp.add_argument("--repeat", type=int, default=5)
    args, rest = parser.parse_known_args()
    if args.command == "record":
        return record(args, rest)
    if rest:
        parser.error(f"unknown arguments: {' '.join(rest)}")
    return compare(args)


if __name__ == "__main__":
    sys.exit(main())
