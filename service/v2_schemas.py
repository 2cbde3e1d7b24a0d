"""Pydantic models of the Open Inference Protocol (KServe v2, Triton's HTTP/REST API) under ``/v2``.

Only the JSON part of a request is modelled: with the binary tensor data extension, tensor bytes follow
the JSON header in the body (its length in the ``Inference-Header-Content-Length`` header) and each such
input names its byte count in ``parameters.binary_data_size``.
"""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

MAX_TENSOR_NAME_CHARS = 64


class V2Error(BaseModel):
    """Every error under ``/v2``: one line, with the HTTP status of the rest of the service."""

    error: str


class V2ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class V2Live(BaseModel):
    live: bool


class V2Ready(BaseModel):
    ready: bool


class V2ModelReady(BaseModel):
    name: str
    ready: bool


class V2TensorMetadata(BaseModel):
    name: str
    datatype: str = Field(..., description="FP32, BYTES, ...")
    shape: list[int] = Field(..., description="-1 for a variable axis (the batch axis)")


class V2ModelMetadata(BaseModel):
    """``GET /v2/models/{name}``. ``versions`` holds the weights' hash (the answers' ``model_version``);
    ``parameters`` the model's ``lsp-export`` metadata (strings, lists JSON-encoded) and the limits."""

    name: str
    versions: list[str]
    platform: str
    inputs: list[V2TensorMetadata]
    outputs: list[V2TensorMetadata]
    parameters: dict[str, str] = Field(default_factory=dict)


class V2RequestInput(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(..., max_length=MAX_TENSOR_NAME_CHARS)
    shape: list[int] = Field(..., max_length=8)
    datatype: str = Field(..., max_length=16)
    parameters: dict[str, Any] | None = None
    data: list[Any] | None = Field(
        None, description="row-major values (nested lists allowed); absent with binary data"
    )


class V2RequestOutput(BaseModel):
    model_config = ConfigDict(extra="forbid")

    name: str = Field(..., max_length=MAX_TENSOR_NAME_CHARS)
    parameters: dict[str, Any] | None = None


class V2InferRequest(BaseModel):
    """The JSON (header) of ``POST /v2/models/{name}/infer``.

    Inputs: ``crops`` FP32 [N, 3, S, S] prepared by ``lsp.preprocess`` (what Triton takes), or
    ``images`` BYTES [N] of encoded PNG/JPEG/WebP crops (alpha = mask) with an optional ``masks``
    BYTES [N] (one mask image per crop). In JSON (no binary data) a BYTES element is base64 text.
    """

    model_config = ConfigDict(extra="forbid")

    id: str | None = Field(None, max_length=256)
    parameters: dict[str, Any] | None = None
    inputs: list[V2RequestInput] = Field(..., max_length=4)
    outputs: list[V2RequestOutput] | None = Field(None, max_length=4)


class V2ResponseOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, Any] | None = None
    data: list[float] | None = Field(None, description="row-major values; absent with binary data")


class V2InferResponse(BaseModel):
    """``dims_m`` FP32 [N, D]: metres, columns as the model's ``dims`` parameter (height, width, length)."""

    model_name: str
    model_version: str
    id: str | None = None
    parameters: dict[str, Any] | None = None
    outputs: list[V2ResponseOutput]
