"""Services, between the routes and the store.

The single writer (``writer``: the thread and its group commits; ``commands``: what
it is asked; ``apply``: the commands applied to ``oscl_core``'s per-stream sessions;
``loading``: a session restored from the store),
HMP features on worker processes (``features``, ``remote``) and their dictionaries
(``dictionaries``), accounts and credentials (``auth``), label sets (``labelset``),
and the WebSocket push (``notifier``). They import the store and the core, never the
layers above them (``tests/test_layering.py``).
"""
