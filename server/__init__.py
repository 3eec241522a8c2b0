"""The FastAPI prediction service, built only on `macformer.runtime` (needs the `serve` extra)."""
