"""The FUMET v2 client against a real NVIDIA Triton server (PyTriton's wheel), on CPU.

``nvidia-pytriton`` needs numpy < 2, so it usually lives in a Python of its own::

    python3.11 -m venv /tmp/ptvenv
    /tmp/ptvenv/bin/pip install nvidia-pytriton 'numpy<2' onnxruntime pillow
    LSP_PYTRITON_PYTHON=/tmp/ptvenv/bin/python python -m pytest tests/fumet/test_client_pytriton.py

Without it (no ``LSP_PYTRITON_PYTHON`` and no ``pytriton`` in this Python) the test is skipped. The
server is ``pytriton_lsp.py`` beside this file: Triton's own server binary and HTTP front end,
serving the exported model through the Python backend (the wheel has no ONNX Runtime backend), with
the names, shapes and metadata parameters of ``lsp-export --triton-repo``'s ``config.pbtxt``. The
wheel's ``tritonserver`` binary is also pointed at the written repository itself: it reads the config
and stops only at the missing ONNX Runtime backend (a full Triton loads it).
"""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from fumet.lsp_client import LocalLSP, V2Client
from lsp.export import random_masked_crops

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
pytestmark = pytest.mark.timeout(240)


def pytriton_python() -> str:
    """A Python with ``pytriton``: ``$LSP_PYTRITON_PYTHON``, else this one; skips the test if none."""
    env = os.environ.get("LSP_PYTRITON_PYTHON")
    if env:
        probe = subprocess.run([env, "-c", "import pytriton"], capture_output=True, text=True, timeout=60)
        if probe.returncode != 0:
            pytest.fail(f"LSP_PYTRITON_PYTHON={env} cannot import pytriton: {probe.stderr.strip()[-300:]}")
        return env
    if importlib.util.find_spec("pytriton") is None:
        pytest.skip(
            "nvidia-pytriton is not installed (it needs numpy<2): set LSP_PYTRITON_PYTHON to a Python with it"
        )
    return sys.executable


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


@pytest.fixture(scope="module")
def tiny_onnx(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import torch

    from lsp.export import export_onnx
    from lsp.model import create_model

    torch.manual_seed(3)
    model = create_model("convnextv2_atto", input_size=32)
    root = tmp_path_factory.mktemp("pytriton_model")
    torch.save({"model_config": model.config.to_dict(), "model": model.state_dict()}, root / "m.pt")
    return export_onnx(root / "m.pt", root / "lsp.onnx", crops=random_masked_crops(2)).onnx_path


@pytest.fixture(scope="module")
def pytriton_exe() -> str:
    return pytriton_python()


@pytest.fixture(scope="module")
def triton(pytriton_exe: str, tiny_onnx: Path) -> Iterator[str]:
    """Triton (PyTriton) serving the model as ``lsp`` on loopback; yields its base URL."""
    python = pytriton_exe
    libdir = subprocess.run(
        [python, "-c", "import sysconfig; print(sysconfig.get_config_var('LIBDIR') or '')"],
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout.strip()
    env = dict(os.environ, PYTHONPATH=str(REPO), OMP_NUM_THREADS="1")
    # Triton's Python backend stub loads libpython dynamically: it must be the interpreter's own build
    # (a system libpython of another patch release breaks its stdlib), so its LIBDIR goes first.
    env["LD_LIBRARY_PATH"] = os.pathsep.join(p for p in (libdir, os.environ.get("LD_LIBRARY_PATH", "")) if p)
    http_port, grpc_port, metrics_port = free_ports(3)
    cmd = [
        python,
        str(HERE / "pytriton_lsp.py"),
        str(tiny_onnx),
        str(http_port),
        str(grpc_port),
        str(metrics_port),
    ]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    ready = threading.Event()

    def read() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line)
            if line.strip() == "READY":
                ready.set()

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + 150
    while not ready.wait(0.5):
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail("PyTriton did not start:\n" + "".join(lines[-30:]))
    try:
        yield f"http://127.0.0.1:{http_port}"
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)


def test_v2_client_on_triton_matches_local_and_caches(triton: str, tiny_onnx: Path, tmp_path: Path) -> None:
    local = LocalLSP(tiny_onnx)
    items = random_masked_crops(7, seed=4)
    client = V2Client.from_url(f"v2+{triton}/lsp", batch_size=3, max_concurrency=2, cache_dir=tmp_path)
    info = client.model_info
    assert info["served_version"] == "1"  # Triton's repository version; the weights' hash is a parameter
    assert client.model_version == local.model_version
    dims = client.predict(items)
    np.testing.assert_allclose(dims, local.predict(items), rtol=1e-5, atol=1e-5)
    assert client.stats.predict_requests == 3 and client.stats.cache_misses == 7
    again = V2Client.from_url(f"v2+{triton}/lsp", cache_dir=tmp_path)
    np.testing.assert_array_equal(again.predict(items), dims)
    assert again.stats.predict_requests == 0 and again.stats.cache_hits == 7


def test_triton_serves_what_the_repository_declares(triton: str, tiny_onnx: Path, tmp_path: Path) -> None:
    from lsp.triton import write_triton_repository

    model_config_pb2 = pytest.importorskip("tritonclient.grpc.model_config_pb2")
    from google.protobuf import text_format

    ours = text_format.Parse(
        (write_triton_repository(tiny_onnx, tmp_path / "repo") / "config.pbtxt").read_text(),
        model_config_pb2.ModelConfig(),
    )
    served = httpx.get(f"{triton}/v2/models/lsp/config", timeout=30).json()
    assert served["max_batch_size"] == ours.max_batch_size
    assert [(t["name"], t["data_type"], t["dims"]) for t in served["input"]] == [
        (t.name, model_config_pb2.DataType.Name(t.data_type), list(t.dims)) for t in ours.input
    ]
    assert [(t["name"], t["data_type"], t["dims"]) for t in served["output"]] == [
        (t.name, model_config_pb2.DataType.Name(t.data_type), list(t.dims)) for t in ours.output
    ]
    params = {k: v["string_value"] for k, v in served["parameters"].items()}
    assert {k: v.string_value for k, v in ours.parameters.items()}.items() <= params.items()


def test_triton_reads_the_written_repository(pytriton_exe: str, tiny_onnx: Path, tmp_path: Path) -> None:
    """Triton's own server (the wheel's binary) reads ``--triton-repo``'s config.pbtxt; loading then
    needs the ONNX Runtime backend, which the PyTriton wheel lacks (READY where a full Triton runs it).
    A config Triton cannot read is reported as such: the check can fail."""
    from lsp.triton import write_triton_repository

    server_dir = (
        Path(
            subprocess.run(
                [
                    pytriton_exe,
                    "-c",
                    "import pathlib, pytriton; print(pathlib.Path(pytriton.__file__).parent)",
                ],
                capture_output=True,
                text=True,
                timeout=60,
                check=True,
            ).stdout.strip()
        )
        / "tritonserver"
    )
    repo = tmp_path / "repo"
    model_dir = write_triton_repository(tiny_onnx, repo, instances=("cpu",))
    broken = write_triton_repository(tiny_onnx, repo, "broken", instances=("cpu",)) / "config.pbtxt"
    broken.write_text(broken.read_text().replace("max_batch_size:", "max_batch_sizes:"))
    http_port, grpc_port, metrics_port = free_ports(3)
    cmd = [str(server_dir / "bin" / "tritonserver"), f"--model-repository={repo}",
           f"--backend-directory={server_dir / 'backends'}", f"--http-port={http_port}",
           f"--grpc-port={grpc_port}", f"--metrics-port={metrics_port}", "--exit-on-error=false"]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    url = f"http://127.0.0.1:{http_port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                if httpx.get(f"{url}/v2/health/live", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                pytest.fail(f"tritonserver did not start: {proc.stdout.read() if proc.stdout else ''}")
            time.sleep(0.5)
        index = {m["name"]: m for m in httpx.post(f"{url}/v2/repository/index", timeout=30).json()}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)
    lsp = index[model_dir.name]
    assert lsp.get("state") == "READY" or (
        "unable to find backend library for backend 'onnxruntime'" in lsp.get("reason", "")
    ), lsp
    assert "state" not in index["broken"], index["broken"]  # its config could not be read at all
