"""The LSP service against a real uvicorn server on loopback: answers, refusals, auth, metrics, 503."""

from __future__ import annotations

import base64
import io
import os
import re
import struct
import threading
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from PIL import Image
from service_doubles import SlowPrior

from service.settings import Settings
from service.testing import LiveServer

from .conftest import REPO

PROBLEM = "application/problem+json"


def png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG")
    return buf.getvalue()


def rgba(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return np.dstack([image, np.where(mask, 255, 0).astype(np.uint8)])


def png_header_only(width: int, height: int) -> bytes:
    """A valid PNG signature + IHDR claiming ``width`` x ``height`` RGB, with a tiny IDAT: a bomb header."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(b"\0" * 64))
        + chunk(b"IEND", b"")
    )


def good_item(seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, (40, 60, 3), dtype=np.uint8)
    mask = np.zeros((40, 60), bool)
    mask[5:35, 10:50] = True
    return image, mask


def multipart(
    images: list[bytes], masks: list[bytes] | None = None
) -> list[tuple[str, tuple[str, bytes, str]]]:
    files = [("image", (f"car{i}.png", data, "image/png")) for i, data in enumerate(images)]
    files += [("mask", (f"mask{i}.png", data, "image/png")) for i, data in enumerate(masks or [])]
    return files


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def assert_problem(resp: httpx.Response, status: int, errors: dict[int, str] | None = None) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"].startswith(PROBLEM)
    body = resp.json()
    assert body["status"] == status and body["type"].startswith("urn:lsp:problem:") and body["detail"]
    if errors is not None:
        assert {e["index"]: e["reason"] for e in body["errors"]} == errors
    return body


def test_kitti_batch_matches_in_process_prior(server, prior, kitti_crops) -> None:
    """Multipart (mask parts) and JSON (RGBA) answers equal SizePrior.predict on the same crops."""
    extra = [good_item(1), good_item(2)]
    crops = list(kitti_crops) + extra
    expected = prior.predict(crops)
    with httpx.Client(base_url=server.url, timeout=60) as client:
        resp = client.post(
            "/predict_dims",
            files=multipart([png(im) for im, _ in crops], [png(m * np.uint8(255)) for _, m in crops]),
        )
        assert resp.status_code == 200, resp.text
        body = resp.json()
        assert body["model"] == {"name": prior.name, "version": prior.version, "input_size": 64}
        got = np.array([[p["height_m"], p["width_m"], p["length_m"]] for p in body["predictions"]])
        assert [p["id"] for p in body["predictions"]] == [str(i) for i in range(len(crops))]
        assert got.shape == (len(crops), 3) and (got > 0).all()
        np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)

        instances = [{"image": b64(png(rgba(im, m))), "id": f"car-{i}"} for i, (im, m) in enumerate(crops)]
        resp = client.post("/v1/predict_dims", json={"instances": instances})
        assert resp.status_code == 200, resp.text
        preds = resp.json()["predictions"]
        assert [p["id"] for p in preds] == [f"car-{i}" for i in range(len(crops))]
        got = np.array([[p["height_m"], p["width_m"], p["length_m"]] for p in preds])
        np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


def ask_concurrently(url: str, crops: list, clients: int) -> np.ndarray:
    """Each crop in its own JSON request, ``clients`` at a time; (N, 3) answers in the crops' order."""

    def ask(i: int) -> np.ndarray:
        data = {"instances": [{"image": b64(png(rgba(*crops[i]))), "id": str(i)}]}
        resp = httpx.post(url + "/predict_dims", json=data, timeout=60)
        assert resp.status_code == 200, resp.text
        p = resp.json()["predictions"][0]
        assert p["id"] == str(i)
        return np.array([p["height_m"], p["width_m"], p["length_m"]])

    with ThreadPoolExecutor(clients) as pool:
        return np.stack(list(pool.map(ask, range(len(crops)))))


def test_concurrent_requests_are_answered_in_order(server, prior) -> None:
    crops = [good_item(s) for s in range(12)]
    np.testing.assert_allclose(
        ask_concurrently(server.url, crops, 8), prior.predict(crops), atol=1e-5, rtol=0
    )


def test_bad_items_are_named_by_index(server) -> None:
    image, mask = good_item()
    truncated = png(image)[:-40]
    with httpx.Client(base_url=server.url, timeout=30) as client:
        resp = client.post(
            "/predict_dims",
            files=multipart(
                [png(image), truncated, png(image), png(image), png(image)],
                [
                    png(mask * np.uint8(255)),
                    png(mask * np.uint8(255)),
                    png(np.zeros_like(mask, np.uint8)),
                    png(np.ones((10, 10), np.uint8) * 255),
                    png(mask * np.uint8(255)),
                ],
            ),
        )
        assert_problem(resp, 422, {1: "undecodable_image", 2: "empty_mask", 3: "mask_size_mismatch"})

        gif = io.BytesIO()
        Image.fromarray(image).save(gif, format="GIF")
        resp = client.post(
            "/predict_dims", files=multipart([png(rgba(image, mask)), gif.getvalue(), b"not an image"])
        )
        assert_problem(resp, 415, {1: "unsupported_image", 2: "unsupported_image"})

        # Bombs: the header's pixel count is refused before any pixel is decoded.
        ok = png(rgba(image, mask))
        resp = client.post(
            "/predict_dims",
            files=multipart([ok, png_header_only(5000, 5000), ok, png_header_only(40000, 40000)]),
        )
        assert_problem(resp, 413, {1: "too_many_pixels", 3: "too_many_pixels"})

        # An RGB crop without alpha or mask is a box crop: the whole crop is the car.
        resp = client.post("/predict_dims", files=multipart([png(image), png(rgba(image, mask))]))
        assert resp.status_code == 200, resp.text
        box, alpha = resp.json()["predictions"]
        assert (box["mask"], alpha["mask"]) == ("box", "alpha")
        full = client.post("/predict_dims", files=multipart([png(rgba(image, np.ones_like(mask)))]))
        assert full.json()["predictions"][0]["height_m"] == pytest.approx(box["height_m"], abs=1e-6)

        resp = client.post(
            "/predict_dims", json={"instances": [{"image": b64(ok)}, {"image": "%%%not base64"}]}
        )
        assert_problem(resp, 422, {1: "bad_base64_image"})


def test_request_level_refusals(server) -> None:
    ok = png(rgba(*good_item()))
    with httpx.Client(base_url=server.url, timeout=30) as client:
        assert_problem(client.post("/predict_dims", json={"instances": []}), 422)
        assert_problem(client.post("/predict_dims", files=[("other", ("x.png", ok, "image/png"))]), 422)
        limit = 8
        resp = client.post("/predict_dims", json={"instances": [{"image": b64(ok)}] * (limit + 1)})
        assert_problem(resp, 413)
        assert_problem(client.post("/predict_dims", files=multipart([ok] * (limit + 1))), 413)
        assert client.post("/predict_dims", files=multipart([ok] * limit)).status_code == 200
        resp = client.post(
            "/predict_dims", content=b"{not json", headers={"content-type": "application/json"}
        )
        assert_problem(resp, 400)
        assert_problem(client.post("/predict_dims", json={"instances": "x"}), 422)
        assert_problem(client.post("/predict_dims", json=[1, 2]), 422)
        assert_problem(
            client.post("/predict_dims", content=b"abc", headers={"content-type": "text/plain"}), 415
        )
        assert_problem(client.post("/predict_dims", content=b"abc"), 415)
        resp = client.post(
            "/predict_dims",
            content=b"--x\r\nbroken",
            headers={"content-type": "multipart/form-data; boundary=x"},
        )
        assert_problem(resp, 400)  # no closing boundary
        assert_problem(client.get("/nowhere"), 404)
        assert_problem(client.get("/predict_dims"), 405)


def test_byte_limit(serve, exported) -> None:
    live = serve(Settings(model_path=exported["onnx"], threads=1, max_bytes=4096, max_wait_ms=0))
    big = np.random.default_rng(0).integers(0, 256, (64, 64, 4), dtype=np.uint8)  # ~16 KiB PNG
    resp = httpx.post(live.url + "/predict_dims", files=multipart([png(big)]), timeout=30)
    assert_problem(resp, 413)


def test_health_ready_model(server, prior) -> None:
    with httpx.Client(base_url=server.url, timeout=30) as client:
        assert client.get("/healthz").json() == {"status": "ok"}
        assert client.get("/readyz").json() == {"status": "ready"}
        info = client.get("/v1/model").json()
        assert info["version"] == prior.version and info["dims"] == ["height", "width", "length"]
        assert (
            info["input_size"] == 64 and info["output_units"] == "m" and info["config_hash"] == "0123456789ab"
        )
        schema = client.get("/openapi.json").json()
        body = schema["paths"]["/predict_dims"]["post"]["requestBody"]["content"]
        assert set(body) == {"application/json", "multipart/form-data"}
        assert "PredictRequest" in schema["components"]["schemas"]


def test_bearer_token(serve, exported) -> None:
    live = serve(Settings(model_path=exported["onnx"], threads=1, token="s3cret", max_wait_ms=0))
    files = multipart([png(rgba(*good_item()))])
    with httpx.Client(base_url=live.url, timeout=30) as client:
        assert client.get("/healthz").status_code == 200
        assert client.get("/readyz").status_code == 200
        assert_problem(client.post("/predict_dims", files=files), 401)
        resp = client.post("/predict_dims", files=files, headers={"Authorization": "Bearer wrong"})
        assert_problem(resp, 401)
        assert resp.headers["www-authenticate"].startswith("Bearer")
        assert_problem(client.get("/v1/model"), 401)
        assert_problem(client.get("/metrics"), 401)
        ok = {"Authorization": "Bearer s3cret"}
        assert client.post("/predict_dims", files=files, headers=ok).status_code == 200
        assert client.get("/v1/model", headers=ok).status_code == 200


def _sample(text: str, name: str, **labels: str) -> float:
    """Sum of the samples of metric ``name`` whose labels include ``labels`` (0 when none)."""
    total = 0.0
    for line in text.splitlines():
        head = line.split(" ", 1)[0]
        if head.split("{", 1)[0] == name and all(f'{k}="{v}"' in head for k, v in labels.items()):
            total += float(line.rsplit(" ", 1)[1])
    return total


def test_metrics_move_with_traffic(server) -> None:
    ok = png(rgba(*good_item()))
    with httpx.Client(base_url=server.url, timeout=30) as client:
        before = client.get("/metrics").text
        for _ in range(3):
            assert client.post("/predict_dims", files=multipart([ok, ok])).status_code == 200
        assert client.post("/predict_dims", json={"instances": []}).status_code == 422
        after = client.get("/metrics").text
    ok_200 = {"route": "/predict_dims", "method": "POST", "status": "200"}
    assert (
        _sample(after, "lsp_http_requests_total", **ok_200)
        - _sample(before, "lsp_http_requests_total", **ok_200)
        == 3
    )
    bad = {"route": "/predict_dims", "status": "422"}
    assert (
        _sample(after, "lsp_http_requests_total", **bad) - _sample(before, "lsp_http_requests_total", **bad)
        == 1
    )
    assert _sample(after, "lsp_predicted_items_total") - _sample(before, "lsp_predicted_items_total") == 6
    assert _sample(after, "lsp_batch_size_count") > _sample(before, "lsp_batch_size_count")
    assert _sample(after, "lsp_inference_seconds_count") > _sample(before, "lsp_inference_seconds_count")
    assert _sample(after, "lsp_http_request_duration_seconds_count", **ok_200) >= 3
    assert "lsp_queue_depth" in after
    assert _sample(after, "lsp_batcher_crops_per_second") > 0  # the speed the delay bound divides by


def test_full_queue_answers_503_with_retry_after(serve, prior) -> None:
    settings = Settings(max_batch=1, queue_size=2, max_items=2, max_wait_ms=0, warmup=False, retry_after_s=3)
    live = serve(settings, SlowPrior(prior, 0.6))
    data = {"instances": [{"image": b64(png(rgba(*good_item())))}]}
    with ThreadPoolExecutor(8) as pool:
        resps = list(
            pool.map(lambda _: httpx.post(live.url + "/predict_dims", json=data, timeout=60), range(8))
        )
    statuses = sorted(r.status_code for r in resps)
    assert 503 in statuses and 200 in statuses and set(statuses) <= {200, 503}, statuses
    refused = next(r for r in resps if r.status_code == 503)
    assert refused.headers["retry-after"] == "3"
    assert_problem(refused, 503)
    metrics = httpx.get(live.url + "/metrics").text
    assert _sample(metrics, "lsp_queue_full_total") == statuses.count(503)


def test_shutdown_drains_in_flight_requests(serve, prior) -> None:
    live = serve(Settings(max_wait_ms=0, warmup=False), SlowPrior(prior, 1.5))
    data = {"instances": [{"image": b64(png(rgba(*good_item())))}]}
    result: dict[str, httpx.Response] = {}

    def ask() -> None:
        result["r"] = httpx.post(live.url + "/predict_dims", json=data, timeout=60)

    thread = threading.Thread(target=ask)
    thread.start()
    time.sleep(0.5)  # the request is now inside the slow predictor
    live.stop()
    thread.join(timeout=30)
    assert result["r"].status_code == 200, result["r"].text
    assert len(result["r"].json()["predictions"]) == 1


@pytest.mark.parametrize("bad", ["threads=0", "max_batch=0", "port=70000"])
def test_settings_refuse_bad_values(bad: str) -> None:
    key, value = bad.split("=")
    with pytest.raises(ValueError, match=key.upper()):
        Settings.from_env({f"LSP_{key.upper()}": value})


def test_the_openvino_engine_serves_the_same_sizes(exported, prior, tmp_path) -> None:
    """``lsp-serve --engine openvino --engine-precision bf16`` (a subprocess: OpenVINO is kept out of
    the test process, see ``tests/bench/test_lsp_engines.py``): GET /v1/model names the engine, and a
    prediction lands within the int8 gate's 5 mm of ONNX Runtime's; a precision without that engine is
    refused."""
    from benchmarks.common import LspService

    image, mask = good_item(3)
    args = ["--engine", "openvino", "--engine-precision", "bf16"]
    with (
        LspService(exported["onnx"], tmp_path / "serve.log", threads=1, extra_args=args) as svc,
        httpx.Client(base_url=svc.url, timeout=30) as client,
    ):
        assert client.get("/v1/model").json()["providers"] == ["OpenVINO CPU (bf16)"]
        resp = client.post("/predict_dims", files=multipart([png(rgba(image, mask))]))
    assert resp.status_code == 200, resp.text
    got = resp.json()["predictions"][0]
    want = prior.predict([(image, mask)])[0]
    assert abs(got["height_m"] - want[0]) < 0.005 and abs(got["length_m"] - want[2]) < 0.005
    with pytest.raises(ValueError, match=r"ENGINE_PRECISION / --engine-precision: .*--engine openvino"):
        Settings.from_env({"LSP_ENGINE_PRECISION": "bf16"})


def test_light_turns_reaches_the_batcher(exported) -> None:
    from service.app import create_app

    app = create_app(Settings(model_path=exported["onnx"], threads=1, light_turns=2))
    with LiveServer(app):
        assert app.state.batcher.light_turns == 2
    assert Settings().light_turns == 3
    with pytest.raises(ValueError, match="light_turns"):
        Settings(light_turns=0)


def test_settings_env_then_flags() -> None:
    env = {"LSP_MAX_BATCH": "16", "LSP_TOKEN": "t", "LSP_PORT": "9000", "LSP_HOST": ""}
    s = Settings.from_env(env, port=9100, max_wait_ms=None)
    assert (s.max_batch, s.token, s.port, s.host, s.max_wait_ms) == (16, "t", 9100, "127.0.0.1", 5.0)


def test_the_readme_first_request_works_verbatim(server) -> None:
    """The README's curl line, as a user copies it: the shipped RGB crop, no mask, answered 200."""
    line = next(ln for ln in (REPO / "README.md").read_text().splitlines() if ln.startswith("curl "))
    match = re.search(r"-F image=@(\S+) http://127\.0\.0\.1:8000(/\S+)", line)
    assert match, line
    path, route = REPO / match.group(1), match.group(2)
    assert path.is_file() and (path.parent / "README.md").is_file()  # shipped, with its licence note
    files = {"image": (path.name, path.read_bytes(), "image/png")}
    resp = httpx.post(server.url + route, files=files, timeout=30)
    assert resp.status_code == 200, resp.text
    (pred,) = resp.json()["predictions"]
    assert pred["mask"] == "box" and 0.5 < pred["height_m"] < 3.0


def test_docs_pages_need_no_cdn(server) -> None:
    """/docs and /redoc load their scripts from the service itself (an offline host shows them)."""
    for page in ("/docs", "/redoc"):
        html = httpx.get(server.url + page, timeout=10)
        assert html.status_code == 200, page
        assets = re.findall(r'(?:src|href)="([^"]+\.(?:js|css))"', html.text)
        assert assets, page
        for url in assets:
            assert url.startswith("/"), f"{page} loads {url} from another host"
            got = httpx.get(server.url + url, timeout=10)
            assert got.status_code == 200 and len(got.content) > 10_000, url


def test_two_inference_workers_answer_each_request_its_own_rows(serve, exported, prior) -> None:
    from service.app import intra_op_threads

    settings = Settings(model_path=exported["onnx"], inference_workers=2, max_batch=1, max_wait_ms=0)
    assert intra_op_threads(settings) == max(1, len(os.sched_getaffinity(0)) // 2)
    assert intra_op_threads(settings.model_copy(update={"threads": 3})) == 3
    assert intra_op_threads(settings.model_copy(update={"inference_workers": 1})) is None
    # The default: one worker per core on ONNX Runtime, each on one thread; one on OpenVINO.
    from service.app import inference_workers

    default = Settings(model_path=exported["onnx"])
    cores = len(os.sched_getaffinity(0))
    assert inference_workers(default) == cores and default.max_batch == 1
    assert intra_op_threads(default) == (None if cores == 1 else 1)
    openvino = default.model_copy(update={"engine": "openvino"})
    assert inference_workers(openvino) == 1 and intra_op_threads(openvino) is None
    live = serve(settings)
    crops = [good_item(s) for s in range(10)]
    np.testing.assert_allclose(ask_concurrently(live.url, crops, 6), prior.predict(crops), atol=1e-5, rtol=0)
    # Both workers ran: the batcher's executor has two threads and ran the network in both.
    names = {t.name for t in threading.enumerate() if t.name.startswith("lsp-infer")}
    assert len(names) == 2, names
