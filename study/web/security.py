"""Who may use ``study serve``: where it listens, the access token, form tokens, headers.

**Where it listens** (`check_bind`). A loopback address (``127.0.0.1``,
``::1``, ``localhost``) needs nothing more; any other (``0.0.0.0``, the
station's address on the lab's network) only with a token: the
participants' answers and the study's progress are not for the network to
read. Refused before anything starts (`study.errors.ServeError`, exit 2).

**The token** (`TokenGuard`). With one (``--token`` or
``STUDY_SERVE_TOKEN``, at least `TOKEN_MIN_LENGTH` characters) every
request must carry it: once in the address, ``?token=...`` (the server then
sets an HttpOnly, SameSite=Strict cookie and sends the browser to the same
address without it), then the cookie; or a header ``Authorization: Bearer
...`` (scripts). Missing: 401; wrong: 403. Compared in constant time.

**The host name.** Without a token the server answers only requests
addressed to a loopback name or address: otherwise a web page elsewhere,
whose name its owner points at 127.0.0.1 (DNS rebinding), could read the
dashboard from the experimenter's browser.

**Form tokens (CSRF)** (`FormSigner`). Every questionnaire form carries a
hidden ``csrf`` field: an HMAC-SHA-256, under a secret drawn when the
application starts, of the station, its participant, the instrument and
the occasion. A post without the token of the form the server rendered for
that participant and that questionnaire is refused (403), so another site
cannot make a participant's browser post an answer, and a page left open
from one participant cannot answer for the next. Nothing is stored per
visitor; a restarted server draws a new secret (open pages reload
themselves and get new tokens).

**Headers.** Every response forbids framing and referrers and is not
cached (``Cache-Control: no-store``: the back button shows no answered form
from the cache); pages have a Content-Security-Policy that runs only their
own inline scripts (a nonce per response) and sends forms and requests only
to this server.
"""

from __future__ import annotations

import hashlib
import hmac
import ipaddress
import secrets
import urllib.parse
from collections.abc import Awaitable, Callable

from starlette.requests import Request
from starlette.responses import PlainTextResponse, RedirectResponse, Response

from study.errors import ServeError

#: the shortest token accepted (a guessable one would protect nothing)
TOKEN_MIN_LENGTH = 16
#: the cookie that carries the token after the first visit
TOKEN_COOKIE = "study_token"
#: the names a loopback server answers to (besides loopback addresses)
LOOPBACK_NAMES = frozenset({"localhost"})
#: the query parameter that carries the token once
TOKEN_PARAMETER = "token"


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address, IPv6 with or without brackets) is this machine."""
    name = host.strip().strip("[]").lower()
    if name in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def check_token(token: str) -> str:
    """``token`` if it can protect the server, else `ServeError` saying how to make one."""
    if len(token) < TOKEN_MIN_LENGTH or not token.isprintable() or any(c.isspace() for c in token):
        raise ServeError(
            f"the token must be at least {TOKEN_MIN_LENGTH} printable characters without spaces"
            f" (got {len(token)} characters); make one with"
            ' `python -c "import secrets; print(secrets.token_urlsafe(24))"`'
        )
    return token


def check_bind(host: str, port: int, token: str | None) -> None:
    """Refuse to listen on ``host``:``port`` as asked (module docstring), with one line."""
    if not 1 <= port <= 65535:
        raise ServeError(f"--port must be from 1 to 65535, got {port}")
    if not host.strip():
        raise ServeError("--host is empty: give an address such as 127.0.0.1")
    if token is not None:
        check_token(token)
    elif not is_loopback(host):
        raise ServeError(
            f"--host {host} is not a loopback address: serving the study to the network needs"
            " a token (--token or env STUDY_SERVE_TOKEN; make one with"
            ' `python -c "import secrets; print(secrets.token_urlsafe(24))"`), or serve on'
            " --host 127.0.0.1"
        )


def _same(given: str, token: str) -> bool:
    return hmac.compare_digest(given.encode("utf-8"), token.encode("utf-8"))


def request_host(request: Request) -> str:
    """The host name the request was addressed to (the ``Host`` header without its port)."""
    # urlsplit understands "[::1]:8765"; Starlette's TrustedHostMiddleware splits at the
    # first colon and would turn an IPv6 address into "["
    header = request.headers.get("host", "")
    try:
        return (urllib.parse.urlsplit(f"//{header}").hostname or "").lower()
    except ValueError:
        return ""


class TokenGuard:
    """The HTTP middleware: host check, token check, security headers (module docstring).

    Without a token only requests addressed to a loopback name or address
    are answered; with one, any (the token protects them).
    """

    def __init__(self, token: str | None) -> None:
        self.token = token

    def _host_allowed(self, host: str) -> bool:
        return self.token is not None or is_loopback(host)

    def _refusal(self, request: Request) -> Response | None:
        """The response refusing ``request``, or None to let it through."""
        host = request_host(request)
        if not self._host_allowed(host):
            return PlainTextResponse(
                f"this server answers only on 127.0.0.1 and localhost, not {host!r}",
                status_code=400,
            )
        if self.token is None:
            return None
        given = request.query_params.get(TOKEN_PARAMETER)
        if given is not None:
            if not _same(given, self.token):
                return PlainTextResponse("wrong access token", status_code=403)
            if request.method in ("GET", "HEAD"):
                # the token leaves the address bar; the cookie carries it from now on
                query = [(k, v) for k, v in request.query_params.multi_items() if k != "token"]
                target = request.url.path + ("?" + urllib.parse.urlencode(query) if query else "")
                redirect = RedirectResponse(target, status_code=303)
                redirect.set_cookie(
                    TOKEN_COOKIE, self.token, httponly=True, samesite="strict", path="/"
                )
                return redirect
            return None
        given = request.cookies.get(TOKEN_COOKIE)
        if given is None:
            auth = request.headers.get("authorization", "")
            scheme, _, value = auth.partition(" ")
            given = value.strip() if scheme.lower() == "bearer" and value.strip() else None
        if given is None:
            return PlainTextResponse(
                "this server needs its access token: open the address `study serve` printed"
                " (it ends in ?token=...)",
                status_code=401,
            )
        if not _same(given, self.token):
            return PlainTextResponse("wrong access token", status_code=403)
        return None

    async def __call__(
        self, request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        nonce = secrets.token_urlsafe(16)
        request.state.nonce = nonce
        response = self._refusal(request) or await call_next(request)
        response.headers["Cache-Control"] = "no-store"
        response.headers["X-Frame-Options"] = "DENY"
        response.headers["X-Content-Type-Options"] = "nosniff"
        response.headers["Referrer-Policy"] = "no-referrer"
        response.headers["Content-Security-Policy"] = (
            f"default-src 'none'; script-src 'nonce-{nonce}'; style-src 'nonce-{nonce}';"
            " connect-src 'self'; form-action 'self'; img-src 'self'; base-uri 'none';"
            " frame-ancestors 'none'"
        )
        return response


class FormSigner:
    """Form tokens and page fingerprints under a secret drawn at start (module docstring)."""

    def __init__(self, secret: bytes | None = None) -> None:
        self._key = secret if secret is not None else secrets.token_bytes(32)

    def _mac(self, purpose: str, parts: tuple[str, ...]) -> str:
        message = "\x1f".join((purpose, *parts)).encode("utf-8")
        return hmac.new(self._key, message, hashlib.sha256).hexdigest()

    def form_token(self, station: str, participant: str, instrument: str, occasion: str) -> str:
        """The ``csrf`` field of the form asking ``instrument`` on ``occasion`` at ``station``."""
        return self._mac("form", (station, participant, instrument, occasion))

    def check_form_token(
        self, token: str, station: str, participant: str, instrument: str, occasion: str
    ) -> bool:
        """Whether ``token`` is the one `form_token` gave for this form."""
        expected = self.form_token(station, participant, instrument, occasion)
        return hmac.compare_digest(token.encode("utf-8"), expected.encode("utf-8"))

    def page_id(self, *parts: str) -> str:
        """A short opaque fingerprint of what a page shows (its poll reloads it when it changes).

        Opaque, so the participant's poll answer says nothing of the study.
        """
        return self._mac("page", parts)[:16]
