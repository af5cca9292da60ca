"""The policy server under a short bounded load on localhost (``clap_lightning.serving.soak``; the minutes-long
soak is ``benchmarks/bench_soak.py``): HTTP and openpi clients all answered, every malformed request and frame
refused with a 4xx or a websocket protocol error, hang-ups survived, the server alive and its memory flat."""

from __future__ import annotations

import pytest

pytest.importorskip("openpi_client", reason="needs openpi-client (the test extra)")


def test_a_short_soak_serves_every_client_and_refuses_every_malformed_request():
    from clap_lightning.serving.soak import malformed_cases, run_soak

    report = run_soak(seconds=5, http_clients=2, openpi_clients=2, abusers=1, warmup_s=2)
    assert report["alive"]
    for kind in ("http", "openpi", "malformed"):
        assert report[kind]["errors"] == 0, report[kind]["error_samples"]
    assert report["http"]["served"] >= 2 and report["openpi"]["served"] >= 2
    assert report["server_served"] >= report["http"]["served"] + report["openpi"]["served"]
    every = [name for name, _ in malformed_cases("http://127.0.0.1:1", 1, 1)]
    assert len(every) == 21 and report["malformed"]["kinds"] == sorted(every)  # each refused at least once
    assert report["rss_growth_mib"] < 64
