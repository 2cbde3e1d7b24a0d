"""The API's routers: predict, health, model, metrics, and v2 (the Open Inference Protocol)."""
