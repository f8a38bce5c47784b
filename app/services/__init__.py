"""Services, between the routes and the store.

The single writer (``writer``: graphs, group commit, queue, leases), HMP features on
worker processes (``features``) and their dictionaries (``dictionaries``), accounts and
credentials (``auth``), and the WebSocket push (``notifier``). They import the store and
the core, never the layers above them (``tests/test_layering.py``).
"""
