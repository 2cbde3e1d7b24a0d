"""``lsp-serve``: run the LSP service under uvicorn.

    lsp-serve --model models/lsp.onnx --port 8000 --threads 2 --max-batch 2 --max-wait-ms 5

Every flag falls back to its ``LSP_*`` environment variable (``LSP_MODEL_PATH``, ``LSP_PORT``,
``LSP_TOKEN``, ...), then to the default shown by ``--help``. The token is best passed by environment.

Startup is checked in the order that fails fastest: settings, then the port is bound, then the model is
opened and validated, then warmed on a real crop; only then does uvicorn start ("startup complete").
Any failure is one line on stderr (``lsp-serve: ...``) and exit status 1.
"""

from __future__ import annotations

import argparse
import logging
import socket
from pathlib import Path

import uvicorn

from lsp.cli import configure_logging
from service.app import create_app, load_predictor, warm_up
from service.predictor import Predictor
from service.server import LspServer, limit_malloc_arenas, listen_socket, uvicorn_options
from service.settings import ENV_PREFIX, Settings

log = logging.getLogger("service")

FLAGS: dict[str, str] = {  # flag -> Settings field
    "--model": "model_path",
    "--model-name": "model_name",
    "--host": "host",
    "--port": "port",
    "--threads": "threads",
    "--inference-workers": "inference_workers",
    "--engine": "engine",
    "--engine-precision": "engine_precision",
    "--decode-threads": "decode_threads",
    "--decode-nice": "decode_nice",
    "--max-batch": "max_batch",
    "--max-wait-ms": "max_wait_ms",
    "--queue-size": "queue_size",
    "--max-queue-delay-s": "max_queue_delay_s",
    "--max-client-requests": "max_client_requests",
    "--light-turns": "light_turns",
    "--refusal-delay-s": "refusal_delay_s",
    "--refusal-jitter": "refusal_jitter",
    "--forwarded-allow-ips": "forwarded_allow_ips",
    "--max-items": "max_items",
    "--max-bytes": "max_bytes",
    "--max-inflight-bytes": "max_inflight_bytes",
    "--max-pixels": "max_pixels",
    "--max-request-pixels": "max_request_pixels",
    "--min-crop-px": "min_crop_px",
    "--decode-queue": "decode_queue",
    "--heavy-request-pixels": "heavy_request_pixels",
    "--heavy-client-requests": "heavy_client_requests",
    "--token": "token",
    "--retry-after-s": "retry_after_s",
    "--log-level": "log_level",
    "--keep-alive-s": "keep_alive_s",
    "--header-timeout-s": "header_timeout_s",
    "--body-timeout-s": "body_timeout_s",
    "--limit-concurrency": "limit_concurrency",
    "--max-header-bytes": "max_header_bytes",
    "--graceful-timeout-s": "graceful_timeout_s",
    "--http": "http",
    "--malloc-arenas": "malloc_arenas",
}
BOOL_FLAGS: dict[str, str] = {
    "--spin-wait": "spin_wait",
    "--warmup": "warmup",
    "--access-log": "access_log",
    "--server-timing": "server_timing",
    "--decode-light-thread": "decode_light_thread",
}
_TYPES: dict[str, type] = {
    "model_path": Path,
    "model_name": str,
    "host": str,
    "forwarded_allow_ips": str,
    "token": str,
    "log_level": str,
    "http": str,
    "engine": str,
    "engine_precision": str,
}


def build_parser() -> argparse.ArgumentParser:
    """Flags mirror ``Settings``; an unset flag is absent from the namespace (environment, then default)."""
    p = argparse.ArgumentParser(
        prog="lsp-serve",
        description="Serve an lsp-export ONNX model over HTTP (POST /predict_dims). "
        "Each flag falls back to its LSP_<NAME> environment variable, then to the default shown.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    fields = Settings.model_fields
    for flag, name in FLAGS.items():
        f = fields[name]
        kind = _TYPES.get(name) or (float if isinstance(f.default, float) else int)
        help_text = f"{f.description} (env {ENV_PREFIX}{name.upper()}; default: {f.default})"
        p.add_argument(flag, dest=name, type=kind, help=help_text)
    for flag, name in BOOL_FLAGS.items():
        f = fields[name]
        help_text = f"{f.description} (env {ENV_PREFIX}{name.upper()}; default: {f.default})"
        p.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, help=help_text)
    return p


class StartupError(Exception):
    """Why the service cannot start, in one line."""


def bind(host: str, port: int) -> socket.socket:
    """The listening socket, bound before the model is loaded (a busy port fails in milliseconds)."""
    try:
        return listen_socket(host, port)
    except OSError as exc:
        raise StartupError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None


def open_model(settings: Settings) -> Predictor:
    """Load, validate and (unless ``--no-warmup``) warm the model; every failure a ``StartupError``."""
    try:
        predictor = load_predictor(settings)
    except Exception as exc:  # missing, corrupt or mismatched model: onnxruntime raises many kinds
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise StartupError(f"cannot load model {settings.model_path}: {first}") from None
    if settings.warmup:
        try:
            warm_up(predictor, settings)
        except Exception as exc:
            raise StartupError(f"model {settings.model_path} failed its warm-up: {exc}") from None
    return predictor


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = Settings.from_env(**vars(args))
    except ValueError as exc:
        raise SystemExit(f"lsp-serve: {exc}") from None
    if settings.model_path is None:
        raise SystemExit("lsp-serve: no model; pass --model MODEL.onnx or set LSP_MODEL_PATH")
    configure_logging(settings.log_level.upper())
    limit_malloc_arenas(settings.malloc_arenas)  # before ONNX Runtime and the pools start threads
    try:
        sock = bind(settings.host, settings.port)
        predictor = open_model(settings)
        app = create_app(settings, predictor, warmed=settings.warmup)
        options = uvicorn_options(settings)
    except (StartupError, ValueError) as exc:
        raise SystemExit(f"lsp-serve: {exc}") from None
    host, port = sock.getsockname()[:2]
    log.info("listening on http://%s:%d (HTTP parser %s)", host, port, options["http"].__name__)
    server = LspServer(uvicorn.Config(app, **options), app)
    server.run(sockets=[sock])
    return 0 if server.started else 1


if __name__ == "__main__":
    raise SystemExit(main())
