"""The ``oscl`` command line.

Research: ``experiment``, ``similarity`` (:mod:`.research`), ``features``,
``learn-dictionaries`` (:mod:`.features`). Service: ``serve`` (the labelling service,
:mod:`.serve`), ``worker`` (a feature-extraction process of the pool, :mod:`.worker`),
``push`` (stream a dataset to it as a robot would), ``export`` and ``import`` (a
stream's labels out and in, over HTTP too; :mod:`.clients`), ``users`` and ``keys``
(accounts and robot keys, straight in the store; :mod:`.accounts`). :mod:`.parser`
builds the parser from those groups.
"""

from __future__ import annotations

from .parser import build_parser, main

__all__ = ["build_parser", "main"]
