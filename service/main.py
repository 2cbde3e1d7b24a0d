"""``lsp-serve``: run the LSP service under uvicorn.

    lsp-serve --model models/lsp.onnx --port 8000 --threads 2 --max-batch 32 --max-wait-ms 5

Every flag falls back to its ``LSP_*`` environment variable (``LSP_MODEL_PATH``, ``LSP_PORT``,
``LSP_TOKEN``, ...), then to the default shown by ``--help``. The token is best passed by environment.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import uvicorn

from lsp.cli import configure_logging
from service.app import create_app
from service.settings import ENV_PREFIX, Settings

FLAGS: dict[str, str] = {  # flag -> Settings field
    "--model": "model_path",
    "--host": "host",
    "--port": "port",
    "--threads": "threads",
    "--decode-threads": "decode_threads",
    "--max-batch": "max_batch",
    "--max-wait-ms": "max_wait_ms",
    "--queue-size": "queue_size",
    "--max-items": "max_items",
    "--max-bytes": "max_bytes",
    "--max-pixels": "max_pixels",
    "--token": "token",
    "--retry-after-s": "retry_after_s",
    "--log-level": "log_level",
    "--keep-alive-s": "keep_alive_s",
    "--graceful-timeout-s": "graceful_timeout_s",
}
BOOL_FLAGS: dict[str, str] = {"--spin-wait": "spin_wait", "--warmup": "warmup"}
_TYPES: dict[str, type] = {"model_path": Path, "host": str, "token": str, "log_level": str}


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        settings = Settings.from_env(**vars(args))
    except ValueError as exc:
        raise SystemExit(f"lsp-serve: {exc}") from None
    if settings.model_path is None:
        raise SystemExit("lsp-serve: no model; pass --model MODEL.onnx or set LSP_MODEL_PATH")
    configure_logging(settings.log_level.upper())
    app = create_app(settings)
    uvicorn.run(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        timeout_graceful_shutdown=int(settings.graceful_timeout_s),
        access_log=False,
        timeout_keep_alive=settings.keep_alive_s,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
