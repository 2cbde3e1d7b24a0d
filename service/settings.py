"""Service settings: defaults, overridden by ``LSP_*`` environment variables, overridden by flags.

Every field maps to one environment variable, ``LSP_`` + the field name in capitals
(``LSP_MODEL_PATH``, ``LSP_MAX_BATCH``, ``LSP_TOKEN``, ...) and to one ``lsp-serve`` flag
(``--model``, ``--max-batch``, ``--token``, ...).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator

from lsp.preprocess import MIN_CROP_PX

ENV_PREFIX = "LSP_"
# Fields where an empty environment value is a value (refused by validation), not "unset".
EMPTY_IS_A_VALUE: frozenset[str] = frozenset({"token"})
# The default per-item pixel limit is (PIXELS_PER_INPUT_SIDE x the model's input side) squared.
PIXELS_PER_INPUT_SIDE = 8
HEAVY_INPUTS_PER_REQUEST = 16  # default heavy request: as many pixels as 16 network inputs
LogLevel = Literal["critical", "error", "warning", "info", "debug", "trace"]
HttpImpl = Literal["auto", "httptools", "h11"]
Engine = Literal["onnxruntime", "openvino"]
EnginePrecision = Literal["f32", "bf16"]


class Settings(BaseModel):
    """What one ``lsp-serve`` process is configured with (immutable once the app is built)."""

    model_config = ConfigDict(frozen=True, extra="forbid", protected_namespaces=())

    model_path: Path | None = Field(None, description="ONNX model written by lsp-export")
    model_name: str = Field(
        "lsp",
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$",
        description="the model's name in the Open Inference Protocol routes (/v2/models/<name>)",
    )
    host: str = Field("127.0.0.1", description="interface to bind (0.0.0.0 inside a container)")
    port: int = Field(8000, ge=0, le=65535, description="TCP port (0: any free port)")
    threads: int | None = Field(
        None, ge=1, description="ONNX Runtime threads of each inference worker (None: cores / workers)"
    )
    inference_workers: int | None = Field(
        None,
        ge=1,
        description="batches the network runs at once, each in its own thread, on one session (None: "
        "one per core with onnxruntime, each on one thread, the fastest split measured on 2 cores; 1 "
        "with openvino, which spreads one batch over the cores itself)",
    )
    decode_threads: int = Field(2, ge=1, description="threads decoding and preparing crops")
    decode_nice: int = Field(
        10,
        ge=0,
        le=19,
        description="niceness added to the decode threads (Linux): on busy cores the network runs "
        "first, so large images cost other clients less (and small ones decode a little slower)",
    )
    spin_wait: bool = Field(
        False, description="let idle ONNX Runtime threads spin (they compete with decoding)"
    )
    engine: Engine = Field(
        "onnxruntime",
        description="what runs the network: onnxruntime (its CPU provider) or openvino (OpenVINO's CPU "
        "plugin, the openvino extra; 2.2x ONNX Runtime on ConvNeXt in bf16 or int8 with AVX-512 BF16)",
    )
    engine_precision: EnginePrecision = Field(
        "f32",
        description="OpenVINO's precision for the float ops (an int8 file's quantised ops run in int8 "
        "either way): f32 or bf16 (openvino engine only)",
    )
    max_batch: int = Field(
        1, ge=1, description="most crops in one network run (1: fastest on CPU cores; raise it on a GPU)"
    )
    max_wait_ms: float = Field(5.0, ge=0, description="longest a crop waits for others to fill a batch")
    queue_size: int = Field(512, ge=1, description="most crops waiting for the network; beyond: 503")
    max_queue_delay_s: float = Field(
        1.0,
        gt=0,
        description="refuse a request whose crops would wait longer than this for the network "
        "(queued crops / measured crops per s); 503",
    )
    light_turns: int = Field(
        3,
        ge=1,
        description="under a flood, requests of light clients (few in flight) served per request of "
        "the overdue heavy clients (many in flight, oldest waiting over twice max_queue_delay_s); "
        "1: turn about",
    )
    max_client_requests: int = Field(
        16,
        ge=0,
        description="most requests one client address has in flight at once; beyond: 429 + Retry-After "
        "(0: no limit)",
    )
    refusal_delay_s: float = Field(
        0.5,
        ge=0,
        le=5,
        description="hold a 429 or an overload 503 this long before answering (a tarpit: a client "
        "that retries at once cannot flood the event loop; other requests go on meanwhile)",
    )
    refusal_jitter: float = Field(
        0.3,
        ge=0,
        lt=1,
        description="draw each refusal's hold from refusal_delay_s x (1 +- this share), so that a "
        "flood's refused connections do not all come back in the same instant (0: a fixed hold)",
    )
    forwarded_allow_ips: str = Field(
        "127.0.0.1",
        description="addresses whose X-Forwarded-For names the client (uvicorn's; '*': any; a proxy "
        "in front of the service must be listed, or every request counts as the proxy's)",
    )
    max_items: int = Field(64, ge=1, description="most crops in one request; beyond: 413")
    max_bytes: int = Field(
        16 * 1024 * 1024, ge=1024, description="largest request body in bytes; beyond: 413"
    )
    max_inflight_bytes: int = Field(
        256 * 1024 * 1024, ge=1024, description="most body bytes held at once, all requests; beyond: 503"
    )
    max_pixels: int | None = Field(
        None,
        ge=1,
        description=f"largest image or mask (W*H, read from its header); 413. None: "
        f"({PIXELS_PER_INPUT_SIDE} x the model's input side) squared",
    )
    max_request_pixels: int = Field(
        4096 * 4096, ge=1, description="most pixels (images + masks, from headers) per request; 413"
    )
    min_crop_px: int = Field(
        MIN_CROP_PX, ge=1, description="shortest image side accepted, pixels; below: 422"
    )
    heavy_request_pixels: int | None = Field(
        None,
        ge=1,
        description="a request with more pixels than this (from headers) decodes on all but one of the "
        f"decode threads, so lighter requests never wait behind it. None: {HEAVY_INPUTS_PER_REQUEST} x "
        "the model's input side squared",
    )
    heavy_client_requests: int = Field(
        4,
        ge=0,
        description="a client with at least this many requests in flight, while other clients have "
        "some too, decodes in the heavy lane (all decode threads but one), so a flood of small crops "
        "leaves a thread to the others (0: by pixels only)",
    )
    decode_light_thread: bool = Field(
        True,
        description="the decode thread kept free of heavy requests runs light ones only, without "
        "--decode-nice (2 or more decode threads)",
    )
    decode_queue: int = Field(
        32, ge=1, description="most requests opening or decoding images, or waiting to; beyond: 503"
    )
    token: str | None = Field(None, description="bearer token required on every route but /healthz, /readyz")
    retry_after_s: int = Field(1, ge=1, description="Retry-After seconds sent with a 503")
    warmup: bool = Field(True, description="run the network on a real crop before /readyz says ready")
    log_level: LogLevel = Field("info", description="uvicorn log level")
    access_log: bool = Field(False, description="log one line per request (uvicorn's access log)")
    server_timing: bool = Field(
        False,
        description="a Server-Timing header on each prediction: where its time went (read, decode, "
        "queue, infer; off by default: it tells clients how busy the service is)",
    )
    keep_alive_s: int = Field(5, ge=1, description="idle keep-alive connection timeout, seconds")
    header_timeout_s: float = Field(
        10.0, gt=0, description="a connection must send a request's headers within this; else closed"
    )
    body_timeout_s: float = Field(
        30.0, gt=0, description="longest silence while a request body is read; beyond: 408, closed"
    )
    limit_concurrency: int = Field(
        256, ge=1, description="most connections or requests at once; beyond: uvicorn's plain 503"
    )
    max_header_bytes: int = Field(
        16 * 1024,
        ge=1024,
        description="largest request line + headers (h11: of a head still incomplete); beyond: 400, closed",
    )
    http: HttpImpl = Field(
        "auto", description="HTTP parser: httptools (C) or h11 (pure Python); auto: httptools if installed"
    )
    malloc_arenas: int = Field(
        2,
        ge=0,
        description="glibc malloc arenas (M_ARENA_MAX; 0: glibc's default of 8 per core); "
        "fewer arenas, lower peak RSS under load",
    )
    graceful_timeout_s: float = Field(
        30.0, ge=0, description="how long shutdown waits for in-flight work (fractions allowed); then 503"
    )

    @field_validator("token")
    @classmethod
    def _token_not_blank(cls, value: str | None) -> str | None:
        if value is not None and not value.strip():
            raise ValueError("the token is empty: give a non-empty token or leave it unset (no auth)")
        return value

    @field_validator("engine_precision")
    @classmethod
    def _precision_needs_openvino(cls, value: str, info: ValidationInfo) -> str:
        if value != "f32" and info.data.get("engine") != "openvino":
            raise ValueError(f"precision {value} is an OpenVINO setting: give --engine openvino too")
        return value

    @field_validator("log_level", mode="before")
    @classmethod
    def _lower_level(cls, value: object) -> object:
        return value.lower() if isinstance(value, str) else value

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, **overrides: Any) -> Settings:
        """Settings from ``LSP_*`` variables of ``environ`` (default ``os.environ``), then ``overrides``.

        ``overrides`` whose value is None are ignored, so unset flags keep the environment's value.
        Raises ``ValueError`` naming the bad variable or flag.
        """
        environ = os.environ if environ is None else environ
        values: dict[str, Any] = {}
        for name in cls.model_fields:
            raw = environ.get(ENV_PREFIX + name.upper())
            if raw is not None and (raw != "" or name in EMPTY_IS_A_VALUE):
                values[name] = raw
        values.update({k: v for k, v in overrides.items() if v is not None})
        try:
            return cls.model_validate(values)
        except ValidationError as exc:
            problems = "; ".join(
                f"{ENV_PREFIX}{str(e['loc'][0]).upper()} / --{str(e['loc'][0]).replace('_', '-')}: {e['msg']}"
                for e in exc.errors()
            )
            raise ValueError(f"bad service settings: {problems}") from exc
