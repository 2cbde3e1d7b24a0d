"""``--server-timing``: each prediction's Server-Timing header says where its time went (real uvicorn)."""

from __future__ import annotations

import io
import json

import httpx
import numpy as np
import pytest
from PIL import Image
from service_doubles import SlowPrior

from lsp.preprocess import prepare_batch
from service.settings import Settings
from service.timing import STAGES, StageTimer, parse_server_timing

pytestmark = pytest.mark.timeout(120)
DELAY_S = 0.25


def test_stage_timer_stages_add_up_to_total() -> None:
    timer = StageTimer(10.0)
    timer.mark("app", 10.001)
    timer.mark("read", 10.0035)
    timer.mark("infer", 10.2035)
    parsed = parse_server_timing(timer.header())
    assert parsed == pytest.approx({"app": 1.0, "read": 2.5, "infer": 200.0, "total": 203.5}, abs=0.05)
    assert list(parsed) == ["app", "read", "infer", "total"]


def test_parse_server_timing_reads_the_w3c_syntax() -> None:
    value = 'cache;desc="Cache Read";dur=23.2, miss, db;dur=53, app;dur=47.2;desc=x'
    assert parse_server_timing(value) == {"cache": 23.2, "db": 53.0, "app": 47.2}
    with pytest.raises(ValueError, match="db;dur=fast"):
        parse_server_timing("db;dur=fast")


def test_the_flag_turns_it_on() -> None:
    from service.main import build_parser

    assert Settings.from_env(**vars(build_parser().parse_args(["--server-timing"]))).server_timing
    assert not Settings.from_env(**vars(build_parser().parse_args([]))).server_timing


def _rgba_png(crop: tuple[np.ndarray, np.ndarray]) -> bytes:
    image, mask = crop
    buf = io.BytesIO()
    Image.fromarray(np.dstack([image, np.where(mask, 255, 0).astype(np.uint8)]), "RGBA").save(buf, "PNG")
    return buf.getvalue()


def test_prediction_answers_carry_their_stages(serve, exported, prior, kitti_crops) -> None:
    """Every stage in order, summing to ``total``; the network's delay lands in ``infer``; the header
    is absent by default."""
    settings = Settings(model_path=exported["onnx"], threads=1, max_wait_ms=2, server_timing=True)
    live = serve(settings, SlowPrior(prior, DELAY_S))
    files = [("image", ("car.png", _rgba_png(kitti_crops[0]), "image/png"))]
    with httpx.Client(base_url=live.url, timeout=60) as client:
        resp = client.post("/predict_dims", files=files)
        assert resp.status_code == 200, resp.text
        stages = parse_server_timing(resp.headers["server-timing"])
        assert list(stages) == [*STAGES, "total"]
        assert all(ms >= 0 for ms in stages.values()), stages
        assert sum(stages[s] for s in STAGES) == pytest.approx(stages["total"], abs=0.5)
        assert DELAY_S * 1000 <= stages["infer"] < stages["total"]
        assert stages["queue"] < DELAY_S * 1000  # alone: no batch ahead of it

        # The v2 route too; its FP32 crops need no decoding (no ``open`` stage).
        batch = prepare_batch([kitti_crops[0]], prior.spec)
        body = {
            "inputs": [
                {
                    "name": "crops",
                    "datatype": "FP32",
                    "shape": list(batch.shape),
                    "data": batch.ravel().tolist(),
                }
            ]
        }
        resp = client.post("/v2/models/lsp/infer", content=json.dumps(body))
        assert resp.status_code == 200, resp.text
        v2 = parse_server_timing(resp.headers["server-timing"])
        assert list(v2) == [s for s in STAGES if s != "open"] + ["total"]
        assert v2["infer"] >= DELAY_S * 1000

    plain = serve(Settings(model_path=exported["onnx"], threads=1, max_wait_ms=2), prior)
    resp = httpx.post(f"{plain.url}/predict_dims", files=files, timeout=60)
    assert resp.status_code == 200 and "server-timing" not in resp.headers
