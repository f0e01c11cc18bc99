"""Operations: readiness, Prometheus metrics, structured logs, graceful shutdown, ingest limits."""
