"""Who can reach the review server: Origin, Host and token checks at the handshake, a taken
port, and the Log tab's logs root. Server-level: a WebSocket client speaks viser's protocol
to a real server; the app serves a log it cannot read, so nothing waits for processing."""

from __future__ import annotations

import asyncio
import http.client
import socket
import urllib.error
import urllib.request

import pytest
import viser
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from mapreview.config import Config
from mapreview.errors import ServerError
from mapreview.web.access import AccessPolicy, normalize_origin
from mapreview.web.app import ReviewApp, start_banner


def _app(tmp_path, **web) -> ReviewApp:
    logs = tmp_path / "logs"
    logs.mkdir(exist_ok=True)
    return ReviewApp([logs / "missing.mcap"], Config().with_overrides("web", port=0, **web), out_dir=tmp_path / "out").start()


def _ws(app: ReviewApp, *, origin: str | None = None, headers: dict | None = None, query: str = "") -> int | str:
    """Open viser's WebSocket; the size of the first message when accepted, else the refusal's
    HTTP status."""

    async def run():
        try:
            async with connect(
                f"ws://127.0.0.1:{app.port}/{query}", subprotocols=[f"viser-v{viser.__version__}"],
                origin=origin, additional_headers=headers, open_timeout=30, max_size=None,
            ) as ws:
                return len(await asyncio.wait_for(ws.recv(), 30))
        except InvalidStatus as exc:
            return exc.response.status_code

    return asyncio.run(run())


def _get(app: ReviewApp, path: str = "/", headers: dict | None = None) -> tuple[int, dict, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", app.port, timeout=30)
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


def test_foreign_origin_refused_same_origin_accepted(tmp_path):
    app = _app(tmp_path)
    try:
        assert app.access.token is None  # loopback without --token
        assert _ws(app, origin="http://evil.example") == 403
        assert _ws(app, origin="null") == 403
        assert _ws(app, origin=f"http://localhost:{app.port + 1}") == 403  # another port is another origin
        # the page's own origin, and a client that is no browser (no Origin header)
        assert _ws(app, origin=f"http://127.0.0.1:{app.port}") > 1000
        assert _ws(app) > 1000
        # DNS rebinding: a foreign name that resolves to 127.0.0.1 is refused, page and socket
        status, _, body = _get(app, headers={"Host": f"evil.example:{app.port}"})
        assert status == 403 and b"evil.example" in body and b"<html" not in body.lower()
        assert _ws(app, origin=f"http://evil.example:{app.port}", headers={"Host": f"evil.example:{app.port}"}) in (403, 400)
        assert _get(app, headers={"Origin": "http://evil.example"})[0] == 403  # a foreign page's fetch too
        assert _get(app, headers={"Origin": f"http://127.0.0.1:{app.port}"})[0] == 200
        assert app.access.refused >= 5
        with urllib.request.urlopen(app.url, timeout=30) as resp:
            assert resp.status == 200
    finally:
        app.stop()


def test_allowed_origins_list(tmp_path):
    app = _app(tmp_path, allowed_origins=["https://Review.Example.org/"])
    try:
        assert _ws(app, origin="https://review.example.org") > 1000
        assert _ws(app, origin="https://review.example.org:8443") == 403
        assert _ws(app, origin="http://review.example.org") == 403  # scheme is part of the origin
    finally:
        app.stop()
    assert normalize_origin("HTTPS://a.b:443/") == "https://a.b"
    assert normalize_origin("http://[::1]:80") == "http://[::1]"


def test_token_required_off_loopback(tmp_path):
    app = _app(tmp_path, host="0.0.0.0")
    try:
        token = app.access.token
        assert token and len(token) >= 24
        banner = start_banner(app)
        assert f"?token={token}" in banner and app.url.endswith(f"?token={token}")
        # without the token: neither the page nor the socket
        status, _, body = _get(app)
        assert status == 401 and b"token" in body
        assert _ws(app, origin=f"http://127.0.0.1:{app.port}") == 401
        assert _ws(app, origin=f"http://127.0.0.1:{app.port}", headers={"Cookie": f"{app.access.cookie_name}=wrong"}) == 401
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"http://127.0.0.1:{app.port}/?token=wrong", timeout=30)
        assert err.value.code == 401
        # with it: the page, which hands the browser the token as a cookie for its socket
        status, headers, _ = _get(app, f"/?token={token}")
        assert status == 200
        cookie = headers["set-cookie"]
        assert cookie.startswith(f"{app.access.cookie_name}={token}") and "HttpOnly" in cookie and "SameSite=Strict" in cookie
        assert _ws(app, origin=f"http://127.0.0.1:{app.port}", headers={"Cookie": cookie.split(";")[0]}) > 1000
        assert _ws(app, headers={"Authorization": f"Bearer {token}"}) > 1000
        # the Origin check still applies to a client holding the token
        assert _ws(app, origin="http://evil.example", headers={"Cookie": cookie.split(";")[0]}) == 403
    finally:
        app.stop()


def test_given_token_required_on_loopback_too(tmp_path):
    app = _app(tmp_path, token="s3cret-review-token")
    try:
        assert _get(app)[0] == 401
        assert _get(app, "/?token=s3cret-review-token")[0] == 200
    finally:
        app.stop()
    with pytest.raises(ServerError, match="token"):
        AccessPolicy("0.0.0.0", 8080, None)


def test_taken_port_is_an_error_naming_the_flag(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        app = ReviewApp([tmp_path / "x.mcap"], Config().with_overrides("web", port=port), out_dir=tmp_path / "out")
        with pytest.raises(ServerError, match=rf"127\.0\.0\.1:{port}.*--port"):
            app.start()
        assert app.server is None


def test_log_tab_stays_inside_the_logs_root(tmp_path):
    secret = tmp_path / "secret.bag"
    secret.write_bytes(b"TOPSECRET-CONTENT-0123456789")
    app = _app(tmp_path)
    try:
        root = tmp_path / "logs"
        assert app.logs_root == root.resolve()
        (root / "flight.mcap").write_bytes(b"MYLOGCONTENT-abcdefghijklmnop")
        (root / "notes.txt").write_text("x")
        (root / "link.bag").symlink_to(secret)
        for entry in ("../secret.bag", str(secret), "link.bag", "../../../../etc/hostname", "/etc/hostname", "../nothing-here.bag"):
            with pytest.raises(ServerError) as err:
                app.resolve_log_paths(entry)
            msg = str(err.value)
            # only the reviewer's own words come back: no content, no server path
            assert "outside the logs folder" in msg and "TOPSECRET" not in msg and str(tmp_path) not in msg.replace(entry, "")
        # the same words whether or not the file exists: no probing of the server's disk
        with pytest.raises(ServerError) as a:
            app.resolve_log_paths("../secret.bag")
        with pytest.raises(ServerError) as b:
            app.resolve_log_paths("../secret2.bag")
        assert str(a.value).replace("secret.bag", "X") == str(b.value).replace("secret2.bag", "X")
        with pytest.raises(ServerError, match="not a log"):
            app.resolve_log_paths("notes.txt")
        assert app.resolve_log_paths(" flight.mcap ") == [(root / "flight.mcap").resolve()]
        # A log below the root that cannot be read: the page says why, relative to the root,
        # without the file's bytes; its review would go to its own folder.
        app.wait_ready(60)
        app.open(app.resolve_log_paths("flight.mcap"))
        assert not app.wait_ready(60)
        assert "flight.mcap" in app.error and "MYLOG" not in app.error and str(root) not in app.error
        assert "MYLOG" not in app.status_text
        assert app.out_dir == tmp_path / "flight"
        assert app._shown_paths([root / "flight.mcap"]) == "flight.mcap"
    finally:
        app.stop()


def test_the_token_stays_out_of_written_configs(tmp_path):
    config = Config().with_overrides("web", token="never-in-a-file")
    config.dump(tmp_path / "config.yaml")
    text = (tmp_path / "config.yaml").read_text()
    assert "never-in-a-file" not in text
    assert Config.load(tmp_path / "config.yaml").web.token is None


def test_page_script_and_alive_answer_behind_the_guard(tmp_path):
    """The page carries mapreview's script (gzip or not); the alive answer is the server's start
    id, and like the page it needs the token."""
    import gzip

    from mapreview.web.page import ALIVE_PATH

    app = _app(tmp_path, token="s3cret-review-token")
    try:
        assert _get(app, ALIVE_PATH)[0] == 401
        status, headers, body = _get(app, ALIVE_PATH, {"Authorization": "Bearer s3cret-review-token"})
        assert status == 200 and body.decode() == app.page.boot_id and headers["cache-control"] == "no-store"
        for enc in ("identity", "gzip"):
            status, headers, body = _get(app, "/?token=s3cret-review-token", {"Accept-Encoding": enc})
            html = gzip.decompress(body) if headers.get("content-encoding") == "gzip" else body
            assert status == 200 and int(headers["content-length"]) == len(body)
            assert html.index(b"mapreview-connection") < html.index(b"</head>")  # before viser's own scripts
            assert html.count(b"mapreview-connection") == 1
    finally:
        app.stop()
