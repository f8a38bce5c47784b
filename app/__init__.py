"""oscl's application layer: the labelling service and the ``oscl`` command line.

``main.create_app`` builds the service: the HTTP and WebSocket routes (``api``) and the
browser pages (``web``) over the services (``services``) and the store (``db``).
``cli`` is the command line and ``push`` the robot-side client behind ``oscl push``.
"""
