"""The slim serving install (what docker/Dockerfile.service builds): a fresh venv with only ``.[serve]``.

Docker cannot run here, so this is its stand-in: a plain venv (no system site-packages) gets the
project installed with the ``serve`` extra only, must not contain torch or timm, imports the runtime
and the service, and ``lsp-serve`` answers a real request. Deselect with ``-m "not venv"`` locally.
"""

from __future__ import annotations

import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from .conftest import REPO, png_bytes

pytestmark = pytest.mark.venv
PACKAGES = ("lsp", "service", "fumet", "synth")


def _copy_source(dst: Path) -> Path:
    """The project's installable files (a clean copy: the build must not write into the repo)."""
    dst.mkdir()
    shutil.copy2(REPO / "pyproject.toml", dst)
    readme = REPO / "README.md"
    (dst / "README.md").write_text(readme.read_text() if readme.is_file() else "LSP\n")
    for pkg in PACKAGES:
        if (REPO / pkg).is_dir():
            shutil.copytree(REPO / pkg, dst / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return dst


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_serving_extra_installs_without_torch_and_serves(tmp_path: Path, exported: dict) -> None:
    src = _copy_source(tmp_path / "src")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py, bin_dir = venv / "bin" / "python", venv / "bin"
    install = subprocess.run(
        [str(py), "-m", "pip", "install", "-q", "--disable-pip-version-check", f"{src}[serve]"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert install.returncode == 0, install.stdout + install.stderr
    probe = (
        "import importlib.util as u, sys\n"
        "absent = [m for m in ('torch', 'timm', 'torchvision', 'albumentations') if u.find_spec(m)]\n"
        "assert not absent, f'installed but must not be: {absent}'\n"
        "import lsp.runtime, service.app\n"
        "assert 'torch' not in sys.modules\n"
    )
    subprocess.run([str(py), "-c", probe], check=True, timeout=120)
    # The training tools are installed too; without their extra they say which one to install.
    for tool in ("fumet-train", "lsp-train", "fumet-predict"):
        result = subprocess.run([str(bin_dir / tool), "--help"], capture_output=True, text=True, timeout=120)
        assert result.returncode == 3, (tool, result.stdout, result.stderr)
        assert result.stderr.strip().endswith("pip install 'lsp-fumet[train]'"), result.stderr
        assert "Traceback" not in result.stderr and len(result.stderr.strip().splitlines()) == 1

    port = _free_port()
    server = subprocess.Popen(
        [str(bin_dir / "lsp-serve"), "--model", str(exported["onnx"]), "--port", str(port), "--threads", "1"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        deadline = time.monotonic() + 60
        while True:
            assert server.poll() is None, server.stdout.read() if server.stdout else "lsp-serve exited"
            try:
                if httpx.get(url + "/readyz", timeout=2).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, "lsp-serve did not become ready in 60 s"
            time.sleep(0.2)
        crop = np.zeros((30, 50, 4), np.uint8)
        crop[5:25, 5:45] = (90, 90, 120, 255)
        resp = httpx.post(url + "/predict_dims", files=[("image", ("car.png", png_bytes(crop), "image/png"))])
        assert resp.status_code == 200, resp.text
        assert resp.json()["predictions"][0]["height_m"] > 0
    finally:
        server.send_signal(signal.SIGTERM)
        try:
            code = server.wait(timeout=30)
        finally:
            if server.poll() is None:
                server.kill()
    log = server.stdout.read() if server.stdout else ""
    # uvicorn re-raises the captured SIGTERM after its graceful shutdown: -15 is a clean exit here.
    assert code in (0, -signal.SIGTERM), log
    assert "draining" in log and "Application shutdown complete" in log, log
