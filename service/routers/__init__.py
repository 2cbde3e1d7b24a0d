"""The API's routers: predict, health, model, metrics."""
