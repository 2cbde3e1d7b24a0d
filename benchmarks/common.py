"""Shared plumbing of the benchmark scripts: running the project's CLIs, serving the LSP, reports.

Benchmarks drive the real console scripts (``lsp-synth``, ``lsp-train``, ``lsp-export``,
``lsp-serve``, ``fumet-synth``, ``fumet-train``, ``fumet-eval``) as subprocesses so that each run
exercises exactly what a user types. ``LspService`` starts ``lsp-serve`` on a free loopback port and
always stops it, even when the benchmark fails.
"""

from __future__ import annotations

import json
import logging
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx

from lsp.entry import COMMANDS

log = logging.getLogger("benchmarks")


def machine_description() -> str:
    """'Linux x86_64, 2 CPU cores, torch 2.x' style line for reports."""
    parts = [f"{platform.system()} {platform.machine()}", f"{os.cpu_count()} CPU cores"]
    try:
        import torch

        parts.append(f"torch {torch.__version__}")
        if torch.cuda.is_available():
            parts.append(torch.cuda.get_device_name(0))
    except ImportError:
        pass
    return ", ".join(parts)


def cli(name: str) -> list[str]:
    """Command prefix of one of the project's console scripts.

    The installed script beside this interpreter (or on PATH) when there is one; otherwise this
    interpreter calling the same entry point, so a tree whose scripts are not installed still runs.
    """
    local = Path(sys.executable).with_name(name)
    if local.is_file():
        return [str(local)]
    found = shutil.which(name)
    if found is not None:
        return [found]
    if name not in COMMANDS:
        raise FileNotFoundError(f"console script {name!r} not found and not a known entry point")
    code = f"import sys; from lsp.entry import run; sys.argv[0] = {name!r}; sys.exit(run({name!r}))"
    return [sys.executable, "-c", code]


def child_env(threads: int | None = None) -> dict[str, str]:
    """Environment for child processes: offline hubs, no albumentations update check, thread caps."""
    env = dict(os.environ)
    env.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")
    env.setdefault("HF_HUB_OFFLINE", "1")
    if threads is not None:
        for key in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env[key] = str(threads)
    return env


def run_cli(
    argv: Sequence[str], log_file: Path, *, threads: int | None = None, timeout_s: float | None = None
) -> float:
    """Run a project CLI, teeing its output to ``log_file`` and stderr; returns seconds taken.

    Raises ``RuntimeError`` with the last lines of the log when the command fails.
    """
    name = argv[0]
    log.info("$ %s", " ".join(argv))
    argv = [*cli(name), *argv[1:]]
    log_file.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with log_file.open("wb") as fh:
        proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, env=child_env(threads)
        )
        assert proc.stdout is not None
        try:
            # Raw chunks, not lines: progress bars (carriage returns) pass through as they are.
            while chunk := proc.stdout.read1(65536):
                fh.write(chunk)
                sys.stderr.buffer.write(chunk)
                sys.stderr.flush()
            rc = proc.wait(timeout=timeout_s)
        except BaseException:
            proc.kill()
            proc.wait()
            raise
    seconds = time.perf_counter() - t0
    if rc != 0:
        tail = log_file.read_text(errors="replace")[-3000:]
        raise RuntimeError(f"{name} exited with {rc} after {seconds:.0f} s; see {log_file}:\n{tail}")
    return seconds


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class LspService:
    """``lsp-serve`` as a subprocess on loopback, ready when entered, stopped on exit (even on error).

    Usage::

        with LspService(model_path, log_file) as svc:
            client = LSPClient(svc.url)
    """

    def __init__(
        self,
        model: Path,
        log_file: Path,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        extra_args: Sequence[str] = (),
        threads: int | None = None,
        ready_timeout_s: float = 120.0,
    ) -> None:
        self.model = Path(model)
        self.log_file = log_file
        self.host = host
        self.port = port or free_port(host)
        self.extra_args = list(extra_args)
        self.threads = threads
        self.ready_timeout_s = ready_timeout_s
        self._proc: subprocess.Popen[bytes] | None = None
        self._fh: Any = None

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    def start(self) -> LspService:
        argv = [*cli("lsp-serve"), "--model", str(self.model), "--host", self.host, "--port", str(self.port)]
        argv += self.extra_args
        self.log_file.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.log_file.open("wb")
        log.info("starting lsp-serve on %s (log %s)", self.url, self.log_file)
        self._proc = subprocess.Popen(
            argv,
            stdout=self._fh,
            stderr=subprocess.STDOUT,
            env=child_env(self.threads),
            start_new_session=True,
        )
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self._proc.poll() is not None:
                self.stop()
                raise RuntimeError(f"lsp-serve exited with {self._proc.returncode}; see {self.log_file}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=2.0).status_code == 200:
                    log.info("lsp-serve ready at %s", self.url)
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
        self.stop()
        raise TimeoutError(f"lsp-serve not ready within {self.ready_timeout_s:.0f} s; see {self.log_file}")

    @property
    def pid(self) -> int:
        """The running ``lsp-serve`` process's id (``RuntimeError`` when it is not running)."""
        if self._proc is None:
            raise RuntimeError("lsp-serve is not running")
        return self._proc.pid

    def model_info(self) -> dict[str, Any]:
        return httpx.get(f"{self.url}/v1/model", timeout=10.0).json()

    def metrics_text(self) -> str:
        return httpx.get(f"{self.url}/metrics", timeout=10.0).text

    def stop(self) -> None:
        """SIGTERM (graceful drain), then SIGKILL after 15 s; idempotent."""
        proc, self._proc = self._proc, None
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.info("lsp-serve stopped")
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> LspService:
        return self.start()

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def write_report(out_stem: Path, markdown: str, data: dict[str, Any]) -> tuple[Path, Path]:
    """Write ``<out_stem>.md`` and ``<out_stem>.json``; returns both paths."""
    out_stem.parent.mkdir(parents=True, exist_ok=True)
    md, js = out_stem.with_suffix(".md"), out_stem.with_suffix(".json")
    md.write_text(markdown)
    js.write_text(json.dumps(data, indent=2, default=str) + "\n")
    return md, js


def md_table(header: Sequence[str], rows: Sequence[Sequence[Any]], floatfmt: str = ".3f") -> str:
    """A markdown table; floats formatted with ``floatfmt``, None as an en dash."""

    def cell(v: Any) -> str:
        if v is None:
            return "–"
        if isinstance(v, float):
            return format(v, floatfmt)
        return str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)
