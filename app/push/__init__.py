"""``oscl push``: stream a dataset to a running server, as a robot would.

A dataset is an ``.npz`` of feature vectors (``X``, ``y``), a Washington RGB-D
Object tree (or any folder with such crops below it, such as the shipped samples:
an RGB crop without its depth crop is skipped and said so) or a folder of KITTI
object crops with an ``index.csv`` (README.md,
"Features from RGB-D and LiDAR crops"); each object becomes one ``ObjectCreate``
payload (``features``, ``rgb`` + ``depth`` PNGs, or ``points_f32``) carrying its
ground truth and a ``source_ref`` the robot can recognise it by. Objects are read
lazily and posted in batches (``POST /api/v1/objects/batch``; one at a time with
``batch=1``).

Requests are strictly sequential: the clusterer's result depends on insertion
order, and two requests in flight on two connections may reach the server in
either order. What overlaps with a request in flight is the reading and
encoding of the next batches, on a background thread.

A 503, a 502/504 from a proxy and a connection that failed before an answer
are retried with exponential backoff; any other error stops the push with a
:class:`PushError` that names the object (stream index and ``source_ref``) and
how many objects the server had acknowledged before it.

The package, from the wire up: :mod:`~app.push.payloads` (what is sent),
:mod:`~app.push.transport` (the retrying sender), :mod:`~app.push.client`
(:func:`push_dataset`, the orchestration) and :mod:`~app.push.cli` (the command line).

Example
-------
A server that makes every object a center and asks about it:

>>> import httpx, json, numpy as np, tempfile
>>> def server(request: httpx.Request) -> httpx.Response:
...     objs = json.loads(request.content)["objects"]
...     data = [{"id": i, "role": "center", "label": None, "label_source": "pending",
...              "query_id": i} for i, _ in enumerate(objs)]
...     return httpx.Response(201, json={"data": data, "count": len(data)})
>>> with tempfile.TemporaryDirectory() as tmp:
...     np.savez(f"{tmp}/s.npz", X=np.eye(3), y=np.array(["a", "b", "c"]))
...     s = push_dataset("http://oscl", "key", f"{tmp}/s.npz", progress=False,
...                      transport=httpx.MockTransport(server))
>>> (s.sent, s.centers, s.queries, s.labelled, s.requests)
(3, 3, 3, 0, 1)
"""

from __future__ import annotations

from .cli import API_KEY_ENV, add_push_arguments, run_push
from .client import MAX_BATCH, PushSummary, format_summary, push_dataset
from .payloads import iter_payloads
from .transport import PushError

__all__ = [
    "API_KEY_ENV",
    "MAX_BATCH",
    "PushError",
    "PushSummary",
    "add_push_arguments",
    "format_summary",
    "iter_payloads",
    "push_dataset",
    "run_push",
]
