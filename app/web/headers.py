"""Security headers on HTML responses: a strict Content-Security-Policy, no framing.

The pages load scripts, styles and images only from this origin and run no inline
script (data reaches the scripts through ``data-*`` attributes and JSON blocks), so
an injected ``<script>`` in a label could not run even if escaping failed. The
OpenAPI pages (``/docs``, ``/redoc``) load their viewer from a CDN with inline
script, so they get the framing and referrer headers but not this policy.
"""

from __future__ import annotations

from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = ["CSP", "SecurityHeaders"]

CSP = "; ".join(
    [
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self'",
        "font-src 'self'",
        # 'self' covers ws:/wss: to this host (CSP Level 3).
        "connect-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'self'",
        "frame-ancestors 'none'",
    ]
)
_EXEMPT = ("/docs", "/redoc")


class SecurityHeaders:
    """Adds CSP, ``X-Frame-Options: DENY`` and ``Referrer-Policy`` to ``text/html`` responses."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        exempt = str(scope.get("path", "")).startswith(_EXEMPT)

        async def sending(msg: Message) -> None:
            if msg["type"] == "http.response.start":
                headers = list(msg.get("headers", []))
                ctype = next((v for k, v in headers if k.lower() == b"content-type"), b"")
                if ctype.startswith(b"text/html"):
                    headers += [
                        (b"x-frame-options", b"DENY"),
                        (b"referrer-policy", b"same-origin"),
                    ]
                    if not exempt:
                        headers.append((b"content-security-policy", CSP.encode()))
                    msg["headers"] = headers
            await send(msg)

        await self.app(scope, receive, sending)
