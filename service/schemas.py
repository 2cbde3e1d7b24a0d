"""The API schema (pydantic models), published as the app's OpenAPI document."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

MAX_ID_CHARS = 256  # longest item id, in JSON and in multipart


class Instance(BaseModel):
    """One car crop in a JSON request."""

    model_config = ConfigDict(extra="forbid")

    image: str = Field(
        ..., description="base64 PNG/JPEG/WebP; an RGBA image's alpha is the mask when no mask is given"
    )
    mask: str | None = Field(
        None, description="base64 image of the same size; pixels >= 128 (or 1 for a 0/1 mask) are the car"
    )
    id: str | None = Field(
        None, max_length=MAX_ID_CHARS, description="echoed back (default: the item's index)"
    )


class PredictRequest(BaseModel):
    """``application/json`` body of ``POST /predict_dims``."""

    model_config = ConfigDict(extra="forbid")

    instances: list[Instance] = Field(..., description="crops, answered in this order")


class ModelRef(BaseModel):
    name: str
    version: str = Field(..., description="hash of the weights: answers are cacheable per version")
    input_size: int = Field(..., description="network input side, pixels")


class Prediction(BaseModel):
    """Dimensions of one car, metres; a dimension the model does not predict is null."""

    id: str
    height_m: float | None
    width_m: float | None
    length_m: float | None
    mask: Literal["mask", "alpha", "box"] = Field(
        ...,
        description="which pixels were the car: the mask part, the image's alpha channel, or the whole "
        "crop (box: an RGB crop without a mask, as a 2D detector's box)",
    )


class PredictResponse(BaseModel):
    model: ModelRef
    predictions: list[Prediction]


class ModelInfo(BaseModel):
    """``GET /v1/model``: the served model and the batching limits."""

    model_config = ConfigDict(protected_namespaces=())

    name: str
    version: str
    backbone: str | None
    input_size: int
    dims: list[str]
    output_names: list[str]
    output_units: str
    mean: list[float]
    std: list[float]
    config_hash: str | None
    providers: list[str]
    max_batch: int
    max_items: int
    max_bytes: int
    max_pixels: int = Field(..., description="largest image or mask per item, W*H pixels")
    max_request_pixels: int = Field(..., description="most pixels (images + masks) per request")
    min_crop_px: int = Field(..., description="shortest image side accepted, pixels")
    metadata: dict[str, Any]


class Health(BaseModel):
    status: str


class ItemProblem(BaseModel):
    index: int = Field(..., description="0-based position of the item in the request")
    reason: str = Field(..., description="machine-readable tag, e.g. empty_mask, unsupported_image")
    detail: str


class ProblemDetails(BaseModel):
    """RFC 9457 ``application/problem+json``."""

    type: str
    title: str
    status: int
    detail: str
    instance: str | None = None
    errors: list[ItemProblem | dict[str, Any]] | None = None
