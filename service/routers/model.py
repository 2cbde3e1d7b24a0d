"""``GET /v1/model``: what is served (name, version, input size, dims, normalisation) and the limits."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Request

from service.decoding import DecodeLimits
from service.dependencies import get_predictor, get_settings, require_token
from service.predictor import Predictor
from service.schemas import ModelInfo
from service.settings import Settings

router = APIRouter(tags=["model"], dependencies=[Depends(require_token)])


def model_info(predictor: Predictor, settings: Settings, limits: DecodeLimits) -> ModelInfo:
    meta: dict[str, Any] = predictor.describe()
    spec = predictor.spec
    return ModelInfo(
        name=predictor.name,
        version=predictor.version,
        backbone=meta.get("backbone"),
        input_size=spec.input_size,
        dims=list(predictor.dims),
        output_names=[f"{d}_m" for d in predictor.dims],
        output_units=str(meta.get("output_units", "m")),
        mean=list(spec.mean),
        std=list(spec.std),
        config_hash=None if meta.get("config_hash") is None else str(meta["config_hash"]),
        providers=list(predictor.providers),
        max_batch=settings.max_batch,
        max_items=settings.max_items,
        max_bytes=settings.max_bytes,
        max_pixels=limits.max_pixels,
        max_request_pixels=limits.max_request_pixels,
        min_crop_px=limits.min_crop_px,
        metadata=meta,
    )


@router.get("/v1/model", response_model=ModelInfo, summary="The served model and the service limits")
async def get_model(
    request: Request,
    predictor: Predictor = Depends(get_predictor),
    settings: Settings = Depends(get_settings),
) -> ModelInfo:
    return model_info(predictor, settings, request.app.state.decode_limits)
