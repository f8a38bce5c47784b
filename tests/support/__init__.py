"""Helpers the test suites share (not tests themselves).

* :mod:`tests.support.live`: a free loopback port and ``python -m app.cli`` in the
  repository, for the suites that start real ``oscl`` processes (app, integration,
  browser);
* :mod:`tests.support.api`: what the live-server tests post and check: clustered
  payloads, HTTP helpers that answer the queue, the graph's invariants as the API
  shows them.
"""
