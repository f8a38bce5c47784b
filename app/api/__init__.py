"""The HTTP and WebSocket API (``/api/v1``): one router per resource (``routes``), their
dependencies (``deps``), request and response schemas (``schemas``, one module per resource),
the serialisers (``public``), request bodies (``bodies``), label files, the label card,
the docs, and the one mapping of errors to status codes (``errors``)."""
