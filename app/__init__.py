"""oscl's application layer: the command line (and, with the service issue, the web service)."""
