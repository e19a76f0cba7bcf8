"""``jointflow bench KIND``: each benchmark is a module with add_arguments/main
and prints its figures (ratios against a baseline measured in the same run)."""

from __future__ import annotations

import argparse
import importlib

BENCHES: dict[str, tuple[str, str]] = {
    "accuracy": ("apps.bench.accuracy", "simulated sessions: RMSE of every method"),
    "real": ("apps.bench.real", "accuracy on the public recordings (UTD-MHAD, BROAD)"),
    "supervisor": ("apps.bench.supervisor", "simulated sessions: false alarms, displacements"),
    "pipeline": ("apps.bench.perf", "latency, throughput, filter step, offline, recording"),
    "load": ("apps.bench.load", "16 units x 1 kHz end to end: loss and memory"),
    "flood": ("apps.bench.flood", "one unit's key flooded at 20 kHz into the demo's estimation"),
    "view-overhead": ("apps.bench.view", "what a live viewer costs the estimation's latency"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (module_name, help_text) in BENCHES.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(module_name)
        except ImportError as e:
            # One bench that cannot load (not delivered, a missing optional
            # package) must not take the others down: it says why when chosen.
            p.set_defaults(bench_main=None, bench_error=f"{type(e).__name__}: {e}")
            continue
        module.add_arguments(p)
        p.set_defaults(bench_main=module.main)


def main(args: argparse.Namespace) -> int:
    if args.bench_main is None:
        print(f"jointflow bench {args.bench}: cannot load ({args.bench_error})")
        return 2
    return int(args.bench_main(args) or 0)
