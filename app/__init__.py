"""oscl's application layer: the labelling service, its clients and the command line.

Layers, each importing only those below it (``tests/test_layering.py``):

- ``db`` — the store: tables, engine and migrations, the writer's persistence
  (``repository``), the reads of the routes and pages (``reads``) and the accounts.
- ``services`` — the single writer over ``oscl_core``'s per-stream sessions, HMP
  features (in process or on ``worker`` processes), accounts and credentials,
  label sets and the WebSocket push.
- ``api`` (one router per resource under ``/api/v1``, the serialisers, the
  dependencies) and ``web`` (the browser pages and the pictures drawn on the
  server), assembled by ``main.create_app``, whose lifespan builds the long-lived state.
- ``cli`` (``oscl``), ``push`` (the robot-side client behind ``oscl push``) and
  ``transfer`` (``oscl export`` / ``oscl import``) talk to a running server or the store.

``clock``, ``errors``, ``logs``, ``security`` and ``settings`` are shared by all.
"""
