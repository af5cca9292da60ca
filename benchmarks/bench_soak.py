"""Soak the policy server on localhost for minutes: 8 HTTP and 4 openpi websocket clients in a loop, 2 abusive
clients (malformed bodies and frames, a wrong token, hang-ups mid-body and before the answer); prints requests
served, errors, p50 / p99 latency and the server process's RSS growth after the warm-up::

    python benchmarks/bench_soak.py --seconds 300                      # the tiny offline VLA-0 model
    python benchmarks/bench_soak.py --seconds 300 --checkpoint CKPT    # a trained checkpoint

Exits 1 when a well-behaved request failed, a malformed one was not refused, the server died, or its RSS grew
by more than ``--max_growth_mib``.
"""

from __future__ import annotations

import argparse
import json

from clap_lightning.serving.soak import run_soak


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.split("::")[0])
    parser.add_argument("--seconds", type=float, default=300.0)
    parser.add_argument("--http_clients", type=int, default=8)
    parser.add_argument("--openpi_clients", type=int, default=4)
    parser.add_argument("--abusers", type=int, default=2)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--warmup_s", type=float, default=30.0)
    parser.add_argument("--max_growth_mib", type=float, default=50.0)
    parser.add_argument("--json", default=None, help="also write the report here")
    return parser


def main() -> None:
    args = build_parser().parse_args()
    report = run_soak(
        args.seconds,
        args.http_clients,
        args.openpi_clients,
        args.abusers,
        args.checkpoint,
        warmup_s=args.warmup_s,
    )
    print(
        f"soak: {report['seconds']:.0f} s, clients {report['clients']}, server answered {report['server_served']}"
    )
    print(f"{'clients':<10} {'served':>8} {'errors':>7} {'p50 ms':>8} {'p99 ms':>8}")
    for kind in ("http", "openpi", "malformed"):
        row = report[kind]
        p50, p99 = (f"{row[k]:.0f}" if row[k] is not None else "-" for k in ("p50_ms", "p99_ms"))
        print(f"{kind:<10} {row['served']:>8} {row['errors']:>7} {p50:>8} {p99:>8}")
        for sample in row["error_samples"]:
            print(f"    {sample}")
    print(
        f"server RSS {report['rss_start_mib']:.0f} MiB after the warm-up -> {report['rss_end_mib']:.0f} MiB "
        f"({report['rss_growth_mib']:+.1f} MiB); alive: {report['alive']}"
    )
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(report, handle, indent=1)
    errors = sum(report[kind]["errors"] for kind in ("http", "openpi", "malformed"))
    if errors or not report["alive"] or report["rss_growth_mib"] > args.max_growth_mib:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
