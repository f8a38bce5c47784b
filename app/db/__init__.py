"""The store: SQLAlchemy tables (``models``, ``tables``), engine set-up and migrations
(``engine``), the writer's ownership of the store (``ownership``) and persistence
(``repository``), the reads of the routes and pages (``reads``), the accounts
(``accounts``), and how a storage fault is told apart from a bug (``faults``)."""
