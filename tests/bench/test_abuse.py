"""The abuse benchmark's reading of the server's own latency histogram (``benchmarks.abuse``)."""

from __future__ import annotations

import os
import pickle

import numpy as np
import pytest
from prometheus_client import generate_latest

from benchmarks.abuse import decode_amplification, overload, server_latency, slow_clients
from service.metrics import ServiceMetrics


def _observe(metrics: ServiceMetrics, status: str, seconds: float, n: int = 1) -> None:
    for _ in range(n):
        metrics.latency.labels("/predict_dims", "POST", status).observe(seconds)


def test_server_latency_is_the_difference_between_two_scrapes() -> None:
    metrics = ServiceMetrics()
    _observe(metrics, "200", 2.0, 50)  # before the phase: must not count
    before = generate_latest(metrics.registry).decode()
    _observe(metrics, "503", 0.003, 98)
    _observe(metrics, "503", 0.7, 2)  # p99 lands in the (0.5, 1.0] bucket
    _observe(metrics, "200", 0.04, 10)
    metrics.latency.labels("/healthz", "GET", "200").observe(9.0)  # another route: ignored
    after = generate_latest(metrics.registry).decode()
    got = server_latency(before, after)
    assert got["503"] == {"count": 100, "p50_le_ms": 5.0, "p99_le_ms": 1000.0}
    assert got["200"] == {"count": 10, "p50_le_ms": 50.0, "p99_le_ms": 50.0}


def test_attacks_can_be_sent_to_a_child_process() -> None:
    crop = (np.zeros((20, 30, 3), np.uint8), np.ones((20, 30), bool))
    model = {"max_pixels": 64 * 64, "max_items": 4, "max_request_pixels": 3 * 64 * 64}
    attacks = [
        decode_amplification(model, clients=2),
        slow_clients(2, 3),
        overload([crop], clients=3),
        overload([crop], clients=3, addresses=8),
    ]
    for attack in attacks:
        assert pickle.loads(pickle.dumps(attack)) == attack
    assert attacks[0].args[2] == 2 and "3 x 64x64" in attacks[0].detail
    assert attacks[2].args[3] == ("127.0.0.2",) and "from 127.0.0.2," in attacks[2].detail
    assert len(attacks[3].args[3]) == 8 and "from 127.0.0.2-9," in attacks[3].detail
    assert "127.0.0.1" not in attacks[3].args[3]  # the normal client's address


def test_abuse_report_names_the_parser_and_the_load() -> None:
    from benchmarks.abuse import abuse_markdown

    data = {
        "baseline": {"p50_ms": 100.0, "p99_ms": 150.0, "statuses": {"200": 10}},
        "idle_rss_mb": 200.0,
        "attacks": {},
        "checks": {"overload: normal p99 <= 3x baseline": True},
        "model": {"name": "m", "input_size": 64, "max_pixels": 1, "max_request_pixels": 2},
        "normal_concurrency": 2,
        "seconds_per_phase": 30.0,
        "http_parser": "httptools",
        "load_average": [0.5, 1.75],
    }
    text = abuse_markdown(data, "test machine")
    assert "HTTP parser httptools" in text and "load average 0.50 before, 1.75 after" in text
    assert "PASS: overload" in text


def test_stage_breakdown_adds_up_and_picks_the_slowest() -> None:
    from benchmarks.abuse import abuse_markdown
    from benchmarks.http_load import LoadResult

    result = LoadResult()
    for _ in range(199):  # 199 quick answers, then one slow one that waited in the queue
        result.timed.append((0.100, {"read": 10.0, "queue": 20.0, "infer": 60.0, "total": 90.0}))
    result.timed.append((1.000, {"read": 10.0, "queue": 800.0, "infer": 60.0, "total": 870.0}))
    breakdown = result.stage_breakdown()
    assert breakdown is not None and breakdown["requests"] == {"all": 200, "slowest_1pct": 2}
    slowest = breakdown["slowest_1pct"]
    assert slowest["queue"] == 410.0 and slowest["outside"] == 70.0 and slowest["latency"] == 550.0
    assert sum(v for k, v in breakdown["all"].items() if k not in ("total", "latency")) == pytest.approx(
        breakdown["all"]["latency"], abs=0.2
    )
    assert LoadResult().stage_breakdown() is None

    data = {
        "baseline": {"p50_ms": 100.0, "p99_ms": 150.0, "statuses": {"200": 10}, "server_timing": breakdown},
        "idle_rss_mb": 200.0,
        "attacks": {},
        "checks": {},
        "model": {"name": "m", "input_size": 64, "max_pixels": 1, "max_request_pixels": 2},
        "normal_concurrency": 2,
        "seconds_per_phase": 30.0,
    }
    text = abuse_markdown(data, "test machine")
    assert "| no attack | 200 / 2 | 10 / 10 | 24 / 410 | 60 / 60 | 11 / 70 | 104 / 550 |" in text, text


def test_attacks_can_be_chosen_by_name() -> None:
    import pytest

    from benchmarks.abuse import ATTACK_NAMES, attacks_for, run_abuse
    from benchmarks.load_test import build_parser

    crop = (np.zeros((20, 30, 3), np.uint8), np.ones((20, 30), bool))
    model = {"max_pixels": 64 * 64, "max_items": 4, "max_request_pixels": 3 * 64 * 64}
    assert tuple(attacks_for(model, [crop])) == ATTACK_NAMES
    args = build_parser().parse_args(["--abuse", "--abuse-attacks", "overload, 8 addresses", "slow clients"])
    assert args.abuse_attacks == ["overload, 8 addresses", "slow clients"]
    with pytest.raises(SystemExit):
        build_parser().parse_args(["--abuse", "--abuse-attacks", "overlaod"])
    with pytest.raises(ValueError, match="unknown attack"):  # before any request is sent
        run_abuse("http://127.0.0.1:9", 0, [crop], seconds=1, concurrency=1, only=("overlaod",))


def test_cpu_meter_counts_a_busy_child_as_about_one_core() -> None:
    """A child spinning one core reads near 1.0, an idle one near 0; a finished one stops counting."""
    import subprocess
    import sys
    import time

    from benchmarks.abuse import CpuMeter
    from benchmarks.http_load import cpu_seconds

    busy = subprocess.Popen(
        [sys.executable, "-c", "import time\nt = time.time()\nwhile time.time() - t < 30: pass"]
    )
    idle = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        time.sleep(0.5)  # past the interpreter's start-up
        meter = CpuMeter({"server": busy.pid, "attacker": idle.pid})
        time.sleep(2.0)
        cores = meter.cores()
    finally:
        busy.kill()
        idle.kill()
        busy.wait()
        idle.wait()
    assert set(cores) == {"server", "attacker", "normal_client"}
    # On a loaded machine the spinner gets less than a core; it still reads far above the sleeper.
    assert 0.15 < cores["server"] <= 1.1 and cores["attacker"] < 0.05
    assert cores["normal_client"] < 0.5  # this process only slept
    assert cpu_seconds(os.getpid()) >= time.process_time() - 0.05  # /proc agrees with the process clock
    with pytest.raises(OSError):
        cpu_seconds(busy.pid)  # reaped: gone from /proc


def test_abuse_report_shows_the_cores_each_process_used() -> None:
    from benchmarks.abuse import abuse_markdown

    phase = {
        "attack": "flood",
        "normal_client": {"p50_ms": 200.0, "p99_ms": 400.0, "statuses": {"200": 5}},
        "attacker": {"statuses": {"429": 9}, "refused_latency_ms": {"p50": 500.0, "p99": 600.0}},
        "server_latency": {},
        "rss_peak_mb": 250.0,
        "cpu_cores": {"server": 1.21, "attacker": 0.64, "normal_client": 0.1},
    }
    data = {
        "baseline": {"p50_ms": 100.0, "p99_ms": 150.0, "statuses": {"200": 10}, "cpu_cores": {"server": 1.5}},
        "idle_rss_mb": 200.0,
        "attacks": {"overload": phase},
        "checks": {},
        "model": {"name": "m", "input_size": 64, "max_pixels": 1, "max_request_pixels": 2},
        "normal_concurrency": 2,
        "seconds_per_phase": 30.0,
    }
    text = abuse_markdown(data, "test machine")
    assert "cores used: server / attacker / normal client" in text
    assert "1.21 / 0.64 / 0.10" in text and "1.50 / – / –" in text


def test_throughput_run_lets_every_client_in() -> None:
    """The plain load run's clients share one address: the per-address bound must not refuse them
    (it once answered 1,451 of 2,000 requests 429), and the flags must be ones lsp-serve takes."""
    from benchmarks.load_test import build_parser, load_service_args
    from service.main import build_parser as serve_parser
    from service.settings import Settings

    extra = load_service_args(build_parser().parse_args(["--concurrency", "32"]))
    settings = Settings.from_env(**vars(serve_parser().parse_args(["--model", "m.onnx", *extra])))
    assert settings.max_client_requests >= 32 and settings.queue_size >= 64


def test_the_load_tests_memory_check_tells_a_leak_from_the_allocators_last_growth() -> None:
    from benchmarks.load_test import second_half_rss_growth

    plateau = [208.5 + min(28.0, 2.0 * i) for i in range(40)]  # +28 MiB early on, then flat
    leak = [208.5 + 2.0 * i for i in range(40)]  # 2 MiB a sample, all the way
    assert second_half_rss_growth(plateau, 208.5, 237.0) == (236.5, 0.5)  # flat: within 20 MiB
    middle, growth = second_half_rss_growth(leak, 208.5, 288.5)
    assert middle == 248.5 and growth == 40.0  # beyond the default 20 MiB tolerance
    assert second_half_rss_growth([], 208.5, 210.0) == (208.5, 1.5)
