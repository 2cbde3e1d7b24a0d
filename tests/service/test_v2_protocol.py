"""The Open Inference Protocol (``/v2``) of lsp-serve, driven by the official ``tritonclient.http``
client against a real uvicorn server, plus its error answers (status and ``{"error"}`` bodies)."""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Iterator

import httpx
import numpy as np
import pytest
from PIL import Image

from lsp.preprocess import prepare_batch
from service.settings import Settings
from service.testing import LiveServer

httpclient = pytest.importorskip("tritonclient.http", reason="tritonclient[http] (the dev extra) is absent")
from tritonclient.utils import InferenceServerException  # noqa: E402

pytestmark = pytest.mark.timeout(120)
MAX_ITEMS = 8


@pytest.fixture(scope="module")
def v2_server(exported: dict) -> Iterator[LiveServer]:
    from service.app import create_app

    settings = Settings(model_path=exported["onnx"], threads=1, max_items=MAX_ITEMS, max_wait_ms=2)
    live = LiveServer(create_app(settings)).start()
    yield live
    live.stop()


@pytest.fixture
def client(v2_server: LiveServer) -> Iterator[object]:
    c = httpclient.InferenceServerClient(v2_server.url.removeprefix("http://"), network_timeout=60)
    yield c
    c.close()


def rgba_png(crop: tuple[np.ndarray, np.ndarray]) -> bytes:
    image, mask = crop
    buf = io.BytesIO()
    Image.fromarray(np.dstack([image, np.where(mask, 255, 0).astype(np.uint8)]), "RGBA").save(buf, "PNG")
    return buf.getvalue()


def png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, "PNG")
    return buf.getvalue()


def fp32_input(batch: np.ndarray, binary: bool = True) -> object:
    """The ``crops`` tensor (its datatype follows ``batch``'s dtype: FP32 for float32)."""
    datatype = {np.float32: "FP32", np.float64: "FP64"}[batch.dtype.type]
    inp = httpclient.InferInput("crops", list(batch.shape), datatype)
    inp.set_data_from_numpy(batch, binary_data=binary)
    return inp


def bytes_input(name: str, blobs: list[bytes]) -> object:
    inp = httpclient.InferInput(name, [len(blobs)], "BYTES")
    inp.set_data_from_numpy(np.array(blobs, dtype=np.object_))
    return inp


def test_health_and_metadata(client, prior) -> None:
    assert client.is_server_live() and client.is_server_ready() and client.is_model_ready("lsp")
    assert not client.is_model_ready("nope")
    server = client.get_server_metadata()
    assert server["name"] == "lsp-serve" and "binary_tensor_data" in server["extensions"]
    meta = client.get_model_metadata("lsp")
    side = prior.spec.input_size
    assert meta["versions"] == [prior.version]
    assert meta["inputs"] == [{"name": "crops", "datatype": "FP32", "shape": [-1, 3, side, side]}]
    assert meta["outputs"] == [{"name": "dims_m", "datatype": "FP32", "shape": [-1, len(prior.dims)]}]
    params = meta["parameters"]
    assert params["version"] == prior.version and json.loads(params["dims"]) == list(prior.dims)
    assert json.loads(params["mean"]) == list(prior.spec.mean) and int(params["input_size"]) == side
    assert client.get_model_metadata("lsp", model_version=prior.version)["name"] == "lsp"


@pytest.mark.parametrize("binary", [True, False], ids=["binary", "json"])
def test_infer_fp32_crops_matches_the_runtime(client, prior, kitti_crops, binary: bool) -> None:
    batch = prepare_batch(kitti_crops[:3], prior.spec)
    outputs = [httpclient.InferRequestedOutput("dims_m", binary_data=binary)]
    result = client.infer("lsp", [fp32_input(batch, binary)], outputs=outputs, request_id="r1")
    dims = result.as_numpy("dims_m")
    assert dims.dtype == np.float32 and dims.shape == (3, len(prior.dims))
    np.testing.assert_allclose(dims, prior.predict_prepared(batch), atol=1e-5)
    response = result.get_response()
    assert response["model_version"] == prior.version and response["id"] == "r1"


def test_infer_encoded_images_with_and_without_masks(client, prior, kitti_crops) -> None:
    crops = kitti_crops[:4]
    expected = prior.predict(crops)
    got = client.infer("lsp", [bytes_input("images", [rgba_png(c) for c in crops])]).as_numpy("dims_m")
    np.testing.assert_allclose(got, expected, atol=1e-5)
    images = bytes_input("images", [png(img) for img, _ in crops])
    masks = bytes_input("masks", [png(np.where(m, 255, 0).astype(np.uint8)) for _, m in crops])
    np.testing.assert_allclose(client.infer("lsp", [images, masks]).as_numpy("dims_m"), expected, atol=1e-5)


def _refused(call) -> InferenceServerException:
    with pytest.raises(InferenceServerException) as exc:
        call()
    return exc.value


def test_errors_through_tritonclient(client, prior, kitti_crops) -> None:
    side = prior.spec.input_size
    batch = prepare_batch(kitti_crops[:1], prior.spec)
    err = _refused(lambda: client.infer("nope", [fp32_input(batch)]))
    assert err.status() == "404" and "unknown model 'nope'" in err.message()
    err = _refused(lambda: client.infer("lsp", [fp32_input(batch)], model_version="1"))
    assert err.status() == "404" and f"it serves '{prior.version}'" in err.message()
    versioned = client.infer("lsp", [fp32_input(batch)], model_version=prior.version).as_numpy("dims_m")
    np.testing.assert_allclose(versioned, prior.predict_prepared(batch), atol=1e-5)
    assert client.is_model_ready("lsp", model_version=prior.version) and not client.is_model_ready("lsp", "1")
    wrong_shape = np.zeros((1, 3, side, side + 1), np.float32)
    err = _refused(lambda: client.infer("lsp", [fp32_input(wrong_shape)]))
    assert err.status() == "400" and f"[N, 3, {side}, {side}]" in err.message()
    err = _refused(lambda: client.infer("lsp", [fp32_input(batch.astype(np.float64))]))
    assert err.status() == "400" and "must be FP32, got FP64" in err.message()
    too_many = np.repeat(batch, MAX_ITEMS + 1, axis=0)
    err = _refused(lambda: client.infer("lsp", [fp32_input(too_many)]))
    assert err.status() == "413" and f"limit of {MAX_ITEMS}" in err.message()
    empty = (kitti_crops[0][0], np.zeros_like(kitti_crops[0][1]))
    err = _refused(
        lambda: client.infer("lsp", [bytes_input("images", [rgba_png(kitti_crops[1]), rgba_png(empty)])])
    )
    assert err.status() == "422" and "[1] empty_mask" in err.message()


@pytest.mark.parametrize(
    ("path", "body", "status", "needle"),
    [
        ("/v2/models/nope", None, 404, "unknown model"),
        ("/v2/models/lsp/versions/000000000000", None, 404, "has no version"),
        ("/v2/models/lsp/infer", b"{not json", 400, "does not match the v2 schema"),
        (
            "/v2/models/lsp/infer",
            {"inputs": [{"name": "x", "shape": [1], "datatype": "FP32", "data": [1]}]},
            400,
            "inputs must be 'crops'",
        ),
        (
            "/v2/models/lsp/infer",
            {"inputs": [{"name": "crops", "shape": [0, 3, 64, 64], "datatype": "FP32", "data": []}]},
            422,
            "no crop",
        ),
        (
            "/v2/models/lsp/infer",
            {"inputs": [{"name": "crops", "shape": [1, 3, 64, 64], "datatype": "FP32", "data": [1.0]}]},
            400,
            "needs 12288 values, got 1",
        ),
        (
            "/v2/models/lsp/infer",
            {
                "inputs": [
                    {
                        "name": "crops",
                        "shape": [1, 3, 64, 64],
                        "datatype": "FP32",
                        "data": [float("nan")] * 12288,
                    }
                ]
            },
            422,
            "NaN",
        ),
        (
            "/v2/models/lsp/infer",
            {"inputs": [{"name": "images", "shape": [1], "datatype": "BYTES", "data": ["bm90IGFuIGltYWdl"]}]},
            415,
            "not a PNG, JPEG or WebP",
        ),
        ("/v2/nothing-here", None, 404, "Not Found"),
    ],
)
def test_error_bodies(v2_server, prior, path, body, status, needle) -> None:
    assert prior.spec.input_size == 64  # the bodies above are written for the 64 px test model
    url = v2_server.url + path
    if body is None:
        r = httpx.get(url)
    elif isinstance(body, bytes):
        r = httpx.post(url, content=body)
    else:
        r = httpx.post(url, content=json.dumps(body))
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json")
    error = r.json()
    assert set(error) == {"error"} and needle in error["error"] and "\n" not in error["error"]


def test_token_and_readiness_answer_v2_errors(serve, prior) -> None:
    live = serve(Settings(threads=1, token="s3cret", model_name="heights"), prior)
    r = httpx.get(live.url + "/v2/models/heights")
    assert r.status_code == 401 and set(r.json()) == {"error"}
    auth = {"Authorization": "Bearer s3cret"}
    assert httpx.get(live.url + "/v2/models/heights", headers=auth).json()["name"] == "heights"
    assert httpx.get(live.url + "/v2/models/lsp", headers=auth).status_code == 404
    assert httpx.get(live.url + "/v2/health/ready").json() == {"ready": True}  # open, like /readyz


def test_benchmark_load_generators_drive_both_paths(v2_server, prior, kitti_crops) -> None:
    from benchmarks.http_load import run_load, run_v2_load

    v2 = run_v2_load(v2_server.url, kitti_crops[:2], prior.spec, concurrency=2, n_requests=4)
    v1 = run_load(v2_server.url, kitti_crops[:2], concurrency=2, n_requests=4)
    for result in (v1, v2):
        assert (result.requests, result.failures, result.crops) == (4, 0, 8) and result.statuses[200] == 4
    refused = run_v2_load(
        v2_server.url, kitti_crops[:2], prior.spec, concurrency=1, n_requests=2, model="nope"
    )
    assert refused.failures == 2 and refused.statuses[404] == 2


def test_model_name_setting_env_and_flag() -> None:
    from service.main import build_parser

    assert Settings().model_name == "lsp"
    assert Settings.from_env({"LSP_MODEL_NAME": "heights"}).model_name == "heights"
    args = build_parser().parse_args(["--model-name", "cars"])
    assert Settings.from_env({"LSP_MODEL_NAME": "heights"}, **vars(args)).model_name == "cars"
    with pytest.raises(ValueError, match="LSP_MODEL_NAME / --model-name") as exc:
        Settings.from_env({"LSP_MODEL_NAME": "a/b"})
    assert "\n" not in str(exc.value)


def test_full_decode_queue_refuses_encoded_images_but_not_fp32_crops(
    serve, prior, kitti_crops, monkeypatch
) -> None:
    """Encoded images go through the service's decode gate (503 + Retry-After when it is full);
    prepared FP32 crops need no decoding and still go straight to the batcher."""
    import threading
    import time

    from service import decoding

    real = decoding.decode_opened

    def slow(*args: object) -> object:
        time.sleep(1.5)
        return real(*args)

    monkeypatch.setattr(decoding, "decode_opened", slow)
    live = serve(Settings(threads=1, decode_queue=1, decode_threads=1, retry_after_s=2), prior)
    host = live.url.removeprefix("http://")
    images = [rgba_png(kitti_crops[0])]
    first: dict[str, object] = {}

    def decode_one() -> None:
        c = httpclient.InferenceServerClient(host, network_timeout=30)
        first["dims"] = c.infer("lsp", [bytes_input("images", images)]).as_numpy("dims_m")

    thread = threading.Thread(target=decode_one)
    thread.start()
    time.sleep(0.4)  # the first request is inside the (slow) decode
    body = {"inputs": [{"name": "images", "shape": [1], "datatype": "BYTES",
                        "data": [base64.b64encode(images[0]).decode()]}]}  # fmt: skip
    refused = httpx.post(live.url + "/v2/models/lsp/infer", json=body, timeout=30)
    assert refused.status_code == 503 and refused.headers["retry-after"] == "2", refused.text
    assert "decoding or waiting" in refused.json()["error"]
    client = httpclient.InferenceServerClient(host, network_timeout=30)
    batch = prepare_batch(kitti_crops[:1], prior.spec)
    np.testing.assert_allclose(
        client.infer("lsp", [fp32_input(batch)]).as_numpy("dims_m"), prior.predict_prepared(batch), atol=1e-5
    )
    thread.join(30)
    np.testing.assert_allclose(first["dims"], prior.predict(kitti_crops[:1]), atol=1e-5)
