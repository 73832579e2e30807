"""The access token and the authenticating proxy (``studio/ui/auth.py``).

The pure parts (token choice, where a request carries it, the cookie, which client messages
are refused) are tested here directly. Everything that listens on a non-loopback address runs
inside a network namespace of its own that has only ``lo`` (``unshare -n``, as the Ray tests
do), with ``10.77.0.1`` added to ``lo``: a real non-loopback bind that no other machine can
reach. There this module runs itself as a child (``python test_auth.py --child KIND OUT``):
raw HTTP and websocket clients against a training studio behind the proxy, and ``app.py
--host 10.77.0.1``; the child writes what it saw to OUT as JSON and the tests read it.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
HOST = "10.77.0.1"  # added to lo inside the namespace

from studio.ui import auth  # noqa: E402
from studio.overrides import with_settings


# ================================================================== pure functions
@pytest.mark.parametrize("host, loop", [("127.0.0.1", True), ("127.3.4.5", True), ("::1", True), ("[::1]", True),
                                        ("localhost", True), ("0.0.0.0", False), ("10.77.0.1", False),
                                        ("::", False), ("lab-machine", False)])
def test_is_loopback(host, loop):
    assert auth.is_loopback(host) is loop


def test_token_choice():
    assert auth.choose_token("127.0.0.1", None, False, {}) is None
    a, b = auth.choose_token("0.0.0.0", None, False, {}), auth.choose_token("0.0.0.0", None, False, {})
    assert a != b and len(a) >= 32 and a.replace("-", "").replace("_", "").isalnum()  # token_urlsafe(24)
    env = {auth.TOKEN_ENV: "from-env"}
    assert auth.choose_token("0.0.0.0", None, False, env) == "from-env"
    assert auth.choose_token("0.0.0.0", "given", False, env) == "given"
    assert auth.choose_token("127.0.0.1", "given", False, {}) == "given"  # asked for: required on loopback too
    assert auth.choose_token("0.0.0.0", "given", True, env) is None  # --no-token wins
    with pytest.raises(ValueError, match="non-empty"):
        auth.choose_token("0.0.0.0", " ", False, {})


def test_where_a_request_carries_the_token():
    port = 8080
    assert auth.request_token("/?token=abc", {}, port) == ("abc", "url")
    assert auth.request_token("/assets/x.js?websocket=ws&token=a%2Fb", {}, port) == ("a/b", "url")
    cookie = auth.token_cookie(port, "t/=;k").split(";")[0]
    assert auth.request_token("/", {"Cookie": f"other=1; {cookie}"}, port) == ("t/=;k", "cookie")
    assert auth.request_token("/", {"Cookie": auth.token_cookie(8081, "x").split(";")[0]}, port) == (None, "none")
    assert auth.request_token("/", {"Authorization": "Bearer abc"}, port) == ("abc", "header")
    assert auth.request_token("/", {}, port) == (None, "none")
    attrs = [a.strip() for a in auth.token_cookie(port, "abc").split(";")]
    assert attrs[0] == "nds_studio_token_8080=abc" and {"HttpOnly", "SameSite=Strict", "Path=/"} <= set(attrs[1:])


def test_token_comparison_is_constant_time(monkeypatch):
    calls = []
    real = auth.hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return real(a, b)

    monkeypatch.setattr(auth.hmac, "compare_digest", spy)
    assert auth.token_matches("secret", "secret") and not auth.token_matches("secreT", "secret")
    assert not auth.token_matches("", "secret") and not auth.token_matches(None, "secret")
    assert not auth.token_matches("sécret", "secret")  # not ASCII: compared as bytes, no TypeError
    assert len(calls) == 4  # every comparison but the missing token went through compare_digest


def test_same_origin():
    assert auth.same_origin({"Host": "10.0.0.1:8080"})  # not a browser
    assert auth.same_origin({"Host": "10.0.0.1:8080", "Origin": "http://10.0.0.1:8080"})
    assert not auth.same_origin({"Host": "10.0.0.1:8080", "Origin": "http://evil.example"})


def _pack(obj) -> bytes:
    import msgspec

    return msgspec.msgpack.encode(obj)


CAMERA = dict(type="ViewerCameraMessage", wxyz=[1.0, 0, 0, 0], position=[0, 0, 2.0], fov=0.8, near=0.01, far=100.0,
              image_height=700, image_width=1000, look_at=[0, 0, 0], up_direction=[0, 1.0, 0])


@pytest.mark.parametrize("raw, code", [
    ("text", 1003),
    (b"\xc1", 1007),
    (_pack([1, 2]), 1007),
    (_pack({"type": "GuiUpdateMessage", "uuid": "u", "updates": {"update_cb": "x"}}), 1008),
    (_pack({"type": "GuiUpdateMessage", "uuid": "u", "updates": {"value": 1, "min": -9}}), 1008),
    (_pack({"type": "FileTransferStartUpload", "source_component_uuid": "u", "transfer_uuid": "t", "filename": "a.zip",
            "mime_type": "application/zip", "part_count": 20000, "size_bytes": 10**10}), 1009),
    (_pack(dict(CAMERA, fov=float("nan"))), 1007),
    (_pack(dict(CAMERA, position=[0, float("inf"), 0])), 1007),
    (_pack(dict(CAMERA, image_width=10**9)), 1007),
    (_pack({k: v for k, v in CAMERA.items() if k != "wxyz"}), 1007),
])
def test_messages_a_browser_never_sends_are_refused(raw, code):
    problem = auth.client_message_problem(raw, 512 * 1024 * 1024)
    assert problem is not None and problem[0] == code and problem[1]


@pytest.mark.parametrize("msg", [
    CAMERA, dict(CAMERA, image_width=0, image_height=0),  # a hidden canvas
    {"type": "GuiUpdateMessage", "uuid": "u", "updates": {"value": 2.5}},
    {"type": "FileTransferStartUpload", "source_component_uuid": "u", "transfer_uuid": "t", "filename": "a.zip",
     "mime_type": "application/zip", "part_count": 2, "size_bytes": 900_000},
    {"type": "FileTransferPart", "source_component_uuid": "u", "transfer_uuid": "t", "part_index": 0, "content": b"\0" * 1000},
])
def test_what_the_page_sends_passes(msg):
    assert auth.client_message_problem(_pack(msg), 512 * 1024 * 1024) is None


class _Handle:
    def __init__(self, value, options=()):
        self.label, self.value, self.options = "Mask", value, options


class _View:
    def __init__(self):
        self.notices = []

    def notify(self, client, title, body, color=None):
        self.notices.append((client, title, body, color))


@pytest.mark.parametrize("value, ok", [(1.0, True), (0.0, True), (10.0, True), (-0.5, False), (10.5, False),
                                       (float("nan"), False), (float("inf"), False), (True, False)])
def test_check_number(value, ok):
    client = type("C", (), {"client_id": 1})()
    view, h, event = _View(), _Handle(value), type("E", (), {"client": client})()
    assert auth.check_number(view, event, h, 0.0, 10.0, 2.0) is ok
    assert (view.notices == []) is ok
    assert h.value == (value if ok else 2.0)  # refused: the last good value is put back
    if not ok:
        assert view.notices[0][0] is client and "refused" in view.notices[0][1] and view.notices[0][3] == "red"


def test_check_choice():
    view, event = _View(), type("E", (), {"client": type("C", (), {"client_id": 1})()})()
    h = _Handle("mask", options=("mask", "shaded"))
    assert auth.check_choice(view, event, h, "shaded") and view.notices == []
    h.value = "rm -rf"
    assert not auth.check_choice(view, event, h, "shaded") and h.value == "shaded" and len(view.notices) == 1


def test_the_studios_own_assignments_are_trusted():
    """A handle assigned by the studio (a remesh multiplies the regularizer weights) fires its
    callback with no client: no check, no notification, no action logged."""
    view, event = _View(), type("E", (), {"client": None})()
    assert auth.check_number(view, event, _Handle(1e9), 0.0, 10.0, 2.0) and view.notices == []
    assert auth.check_choice(view, event, _Handle("x", options=("a",)), "a")


def test_access_log_goes_to_the_run_folder_once_it_exists(tmp_path, capsys):
    run = tmp_path / "run"
    auth.configure_access_log(run)
    try:
        auth.log_action(type("E", (), {"client": type("C", (), {"client_id": 7})()})(), "pause")
        assert not (run / "access.log").exists()  # no run folder yet: the console only
        run.mkdir()
        auth.log_action(type("E", (), {"client": type("C", (), {"client_id": 8})()})(), "reset")
        auth.log_action(type("E", (), {"client": None})(), "the studio's own change")  # not an action
        lines = (run / "access.log").read_text().splitlines()
        assert len(lines) == 1 and lines[0].endswith("access: client 8: reset")
        out = capsys.readouterr().out
        assert "access: client 7: pause" in out and "access: client 8: reset" in out and "own change" not in out
    finally:
        auth.ACCESS_LOG.handlers = []


# ================================================================== in a loopback-only namespace
def _namespace_reason() -> str | None:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip (iproute2) not found"
    r = subprocess.run(["unshare", "-n", "sh", "-c", f"ip link set lo up && ip addr add {HOST}/32 dev lo"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        return f"cannot make a network namespace here ({r.stderr.strip() or r.returncode}; needs root)"
    return None


NS_REASON = _namespace_reason()
needs_ns = pytest.mark.skipif(NS_REASON is not None, reason=f"no loopback-only namespace: {NS_REASON}")


def in_namespace(kind: str, out: Path, timeout: float = 300) -> dict:
    """Run this file's child ``kind`` in a fresh namespace (lo up, HOST on lo); its JSON report."""
    cmd = f"ip link set lo up && ip addr add {HOST}/32 dev lo && exec '{sys.executable}' '{__file__}' --child {kind} '{out}'"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    env.pop(auth.TOKEN_ENV, None)
    proc = subprocess.Popen(["unshare", "-n", "sh", "-c", cmd], cwd=HERE, env=env, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        raise AssertionError(f"the {kind} child timed out after {timeout} s:\n{stdout[-3000:]}\n{stderr[-3000:]}") from None
    assert proc.returncode == 0 and out.exists(), f"the {kind} child failed ({proc.returncode}):\n{stdout[-3000:]}\n{stderr[-5000:]}"
    return json.loads(out.read_text())


@pytest.fixture(scope="module")
def proxied(tmp_path_factory):
    """What raw clients saw of a training studio behind the proxy on HOST (child ``studio``)."""
    if NS_REASON is not None:
        pytest.skip(f"no loopback-only namespace: {NS_REASON}")
    return in_namespace("studio", tmp_path_factory.mktemp("auth") / "report.json")


@needs_ns
def test_http_without_or_with_a_wrong_token_is_403(proxied):
    assert proxied["no_token"]["status"] == 403 and "access token" in proxied["no_token"]["body"]
    assert proxied["wrong_token"]["status"] == 403
    assert proxied["wrong_cookie"]["status"] == 403
    assert proxied["asset_no_token"]["status"] == 403  # every file, not only the page


@needs_ns
def test_http_with_the_token_in_the_url_then_the_cookie_is_200(proxied):
    right = proxied["right_token"]
    assert right["status"] == 200 and "<html" in right["body"].lower()
    attrs = [a.strip() for a in right["set_cookie"].split(";")]
    assert {"HttpOnly", "SameSite=Strict"} <= set(attrs)
    assert proxied["cookie"]["status"] == 200 and proxied["cookie"]["set_cookie"] is None
    assert proxied["asset"]["status"] == 200 and proxied["asset"]["same_as_viser"], proxied["asset"]
    assert proxied["asset"]["missing"] == 404  # viser's answer, passed on
    assert proxied["url"] == f"http://{HOST}:{proxied['port']}/?token={proxied['token']}"


@needs_ns
def test_viser_itself_is_not_reachable_from_the_network(proxied):
    assert proxied["viser_on_host"] == "refused"


@needs_ns
def test_websocket_needs_the_token_and_then_streams_viser(proxied):
    assert proxied["ws_no_token"] == 403 and proxied["ws_wrong_cookie"] == 403 and proxied["ws_cross_origin"] == 403
    ws = proxied["ws_cookie"]
    assert ws["replay_done"] and ws["gui_components"] >= 10 and ws["binary_messages"] >= 1
    assert ws["mesh_updates"] >= 1  # the live mesh, pushed while the studio trains


@needs_ns
def test_access_log_names_address_and_outcome(proxied):
    lines = proxied["access_log"]
    assert any(l.startswith(f"{HOST}:") and "GET / refused: no token" in l for l in lines), lines
    assert any("refused: wrong token (cookie)" in l for l in lines)
    assert any("websocket refused" in l for l in lines) and any("websocket accepted" in l for l in lines)
    assert any("websocket closed: refused a message" in l for l in lines)
    assert any("client" in l and "weight mask = 3.25" in l for l in lines)  # a control action
    assert any("refused Mask" in l for l in lines)


@needs_ns
def test_malformed_control_messages_leave_the_training_running(proxied):
    bad = proxied["malformed"]
    # closed at the proxy with a reason (viser's page shows it)
    assert bad["text"][0] == 1003 and bad["not_msgpack"][0] == 1007 and bad["handle_internals"][0] == 1008
    assert bad["huge_upload"][0] == 1009 and "MB" in bad["huge_upload"][1] and bad["nan_camera"][0] == 1007
    assert bad["unknown_type"] is not None  # viser drops that connection itself
    # refused in the panels with a notification to that client; the session keeps its values
    for key in ("nan_weight", "negative_weight", "zero_iterations", "unknown_mode", "huge_resolution"):
        assert bad[key] == "value refused", (key, bad[key])
    assert bad["outside_run_folder"] == "Not resumed" and bad["missing_run_folder"] == "Not resumed"
    assert bad["mask_unchanged"] and bad["mask_after"] == pytest.approx(3.25)  # the one valid edit went through
    assert bad["iterations_after"] == bad["iterations_before"]
    assert bad["advanced"], bad  # the training thread went on stepping afterwards
    assert proxied["errors"] == []


@needs_ns
def test_no_token_serves_everyone_with_a_warning(proxied):
    assert proxied["no_token_mode"]["status"] == 200
    warning = proxied["no_token_mode"]["warning"]
    assert "--no-token" in warning and "upload" in warning and "download" in warning and "SSH" in warning


@needs_ns
def test_app_prints_the_token_url_and_guards_the_page(tmp_path):
    r = in_namespace("app", tmp_path / "report.json")
    assert r["url"].startswith(f"http://{HOST}:") and r["url"].endswith("/?token=from-the-environment"), r["url"]
    assert r["printed"] == 1  # the URL with the token is printed once
    assert r["no_token"] == 403 and r["token"] == 200
    assert r["exit"] == 0


# ================================================================== the children
def _http(url: str, headers: dict | None = None) -> dict:
    try:
        with urllib.request.urlopen(urllib.request.Request(url, headers=headers or {}), timeout=30) as r:
            return {"status": r.status, "set_cookie": r.headers.get("Set-Cookie"), "data": r.read()}
    except urllib.error.HTTPError as e:
        return {"status": e.code, "set_cookie": e.headers.get("Set-Cookie"), "data": e.read()}


def _report(r: dict) -> dict:
    out = {k: v for k, v in r.items() if k != "data"}
    out["body"] = r["data"][:2000].decode("utf-8", "replace")
    return out


def _decode(raw: bytes) -> list[dict]:
    """The messages of one viser websocket message (zstd msgpack after a 16-byte header)."""
    import msgspec
    import zstandard

    n, c = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(raw[16 : 16 + c], max_output_size=n)
    return msgspec.msgpack.decode(inner)["messages"]


class RawClient:
    """A websocket client that speaks viser's protocol without a browser; it keeps reading."""

    def __init__(self, url: str, cookie: str | None, origin: str | None = None) -> None:
        self.url, self.cookie, self.origin = url, cookie, origin
        self.messages: list[dict] = []
        self.binary = 0

    async def __aenter__(self) -> "RawClient":
        import viser
        from websockets.asyncio.client import connect

        headers = {k: v for k, v in (("Cookie", self.cookie), ("Origin", self.origin)) if v}
        self.ws = await connect(self.url, subprotocols=[f"viser-v{viser.__version__}"], additional_headers=headers,
                                max_size=None, compression=None)
        self._reader = asyncio.create_task(self._read())
        return self

    async def __aexit__(self, *exc) -> None:
        await self.ws.close()
        self._reader.cancel()

    async def _read(self) -> None:
        async for raw in self.ws:
            self.binary += isinstance(raw, bytes)
            self.messages += _decode(raw)

    async def send(self, obj) -> None:
        await self.ws.send(obj if isinstance(obj, (bytes, str)) else _pack(obj))

    async def until(self, cond, timeout: float = 30.0) -> bool:
        end = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > end or self._reader.done():
                return bool(cond())
            await asyncio.sleep(0.02)
        return True

    def uuid(self, label: str) -> str:
        return next(m["uuid"] for m in self.messages if m["type"].startswith("Gui") and m.get("props", {}).get("label") == label)

    def notices(self) -> list[str]:
        return [m["props"]["title"] for m in self.messages if m["type"] == "NotificationShowMessage"]

    async def closed(self, timeout: float = 30.0) -> tuple[int, str] | None:
        try:
            await asyncio.wait_for(self.ws.wait_closed(), timeout)
        except asyncio.TimeoutError:
            return None
        return self.ws.close_code, self.ws.close_reason


async def _ws_status(url: str, cookie: str | None, origin: str | None = None) -> int:
    from websockets.exceptions import InvalidStatus

    try:
        async with RawClient(url, cookie, origin):
            return 101
    except InvalidStatus as e:
        return e.response.status_code


async def _websockets(r: dict, ws_url: str, cookie: str, session, studio) -> None:
    r["ws_no_token"] = await _ws_status(ws_url, None)
    r["ws_wrong_cookie"] = await _ws_status(ws_url, cookie.split("=")[0] + "=wrong")
    r["ws_cross_origin"] = await _ws_status(ws_url, cookie, origin="http://evil.example")
    async with RawClient(ws_url, cookie) as c:
        done = await c.until(lambda: any(m["type"] == "ReplayDoneMessage" for m in c.messages))
        await c.until(lambda: any(m["type"] == "SceneNodeUpdateMessage" and "vertices" in m.get("updates", {})
                                  for m in c.messages))
        r["ws_cookie"] = {"replay_done": done, "binary_messages": c.binary,
                          "gui_components": sum(m["type"].startswith("Gui") and "props" in m for m in c.messages),
                          "mesh_updates": sum(m["type"] == "SceneNodeUpdateMessage" and "vertices" in m.get("updates", {})
                                              for m in c.messages)}
        uuids = {k: c.uuid(k) for k in ("Mask", "Iterations", "Render mode", "Still resolution", "Run folder",
                                        "Resume from run folder", "Upload dataset (.zip)")}
    bad: dict = {}

    async def closed_by(msg) -> tuple[int, str] | None:
        async with RawClient(ws_url, cookie) as c:
            await c.until(lambda: any(m["type"] == "ReplayDoneMessage" for m in c.messages))
            await c.send(msg)
            return await c.closed()

    update = lambda key, value: {"type": "GuiUpdateMessage", "uuid": uuids[key], "updates": {"value": value}}  # noqa: E731
    bad["text"] = await closed_by("hello")
    bad["not_msgpack"] = await closed_by(b"\xc1\x00\xff")
    bad["handle_internals"] = await closed_by({"type": "GuiUpdateMessage", "uuid": uuids["Mask"], "updates": {"update_cb": "x"}})
    bad["huge_upload"] = await closed_by({"type": "FileTransferStartUpload", "source_component_uuid": uuids["Upload dataset (.zip)"],
                                          "transfer_uuid": "t", "filename": "big.zip", "mime_type": "application/zip",
                                          "part_count": 40000, "size_bytes": 20 * 10**9})
    bad["nan_camera"] = await closed_by(dict(CAMERA, fov=float("nan")))
    bad["unknown_type"] = await closed_by({"type": "NoSuchMessage"})
    mask0, its0 = float(session.weights.mask), int(session.state.iterations)
    bad["iterations_before"] = its0
    async with RawClient(ws_url, cookie) as c:
        await c.until(lambda: any(m["type"] == "ReplayDoneMessage" for m in c.messages))
        n = len(studio.renderers)
        await c.send(CAMERA)  # viser counts a client as connected from its first camera on
        await c.until(lambda: len(studio.renderers) > n)

        async def refused(msg) -> str | None:
            """The title of the notification the message brings ("value refused" for the guards)."""
            n = len(c.notices())
            await c.send(msg)
            await c.until(lambda: len(c.notices()) > n)
            new = c.notices()[n:]
            return None if not new else "value refused" if new[0].endswith(": value refused") else new[0]

        bad["nan_weight"] = (await refused(update("Mask", float("nan"))))
        bad["negative_weight"] = (await refused(update("Mask", -5.0)))
        bad["zero_iterations"] = (await refused(update("Iterations", 0)))
        bad["unknown_mode"] = (await refused(update("Render mode", "no such mode")))
        bad["huge_resolution"] = (await refused(update("Still resolution", 10**9)))
        await c.send(update("Run folder", "../../../etc"))
        bad["outside_run_folder"] = await refused(update("Resume from run folder", True))
        await c.send(update("Run folder", "no-such-run"))
        bad["missing_run_folder"] = await refused(update("Resume from run folder", True))
        bad["mask_unchanged"] = float(session.weights.mask) == mask0
        await c.send(update("Mask", 3.25))
        await c.until(lambda: session.weights.mask == 3.25)
    bad["mask_after"] = float(session.weights.mask)
    bad["iterations_after"] = int(session.state.iterations)
    it = session.iteration
    await asyncio.to_thread(lambda: _wait(lambda: session.iteration >= it + 5 and studio.runner.state == "training"))
    bad["advanced"] = session.iteration >= it + 5 and studio.runner.state == "training"
    r["malformed"] = bad


def _wait(cond, timeout: float = 60.0) -> bool:
    sys.path.insert(0, str(HERE))
    from net_utils import wait_until

    return wait_until(cond, timeout)


def child_studio(out: Path) -> None:
    import logging

    from studio.nds.config import preset
    from studio.nds.session import ReconstructionSession
    from studio.ui import Studio, StudioOptions
    from studio.ui.demo import sphere_dataset

    lines: list[str] = []
    handler = logging.Handler()
    handler.emit = lambda rec: lines.append(rec.getMessage())  # type: ignore[method-assign]
    auth.ACCESS_LOG.addHandler(handler)
    auth.ACCESS_LOG.setLevel(logging.INFO)
    ds = sphere_dataset(n_views=8, size=48, holdout=4, root=out.parent / "sphere")
    cfg = preset("fast")
    cfg = with_settings(cfg, {"init.kind": "sphere", "init.sphere_subdivisions": 2, "optim.iterations": 10**6})
    session = ReconstructionSession.from_dataset(ds, cfg, log=lambda m: None)
    front = auth.open_front(HOST, 8080, None, env={})  # a fresh namespace: 8080 is free
    opts = StudioOptions(autostart=True, eval_every=0, initial_mode="mesh only")  # the mesh is pushed while shown
    studio = Studio(session, ds, options=opts, run_dir=out.parent / "runs" / "run")
    studio.start(front.server)
    r: dict = {"url": front.url, "port": front.proxy.port, "token": front.proxy.token}
    try:
        base = f"http://{HOST}:{front.proxy.port}"
        r["no_token"] = _report(_http(base + "/"))
        r["wrong_token"] = _report(_http(base + "/?token=" + "x" * len(front.proxy.token)))
        right = _http(front.url)
        r["right_token"] = _report(right)
        cookie = right["set_cookie"].split(";")[0]
        r["cookie"] = _report(_http(base + "/", {"Cookie": cookie}))
        r["wrong_cookie"] = _report(_http(base + "/", {"Cookie": cookie.split("=")[0] + "=nope"}))
        # viser's client is one self-contained index.html: fetched gzipped, as a browser does
        gz = {"Cookie": cookie, "Accept-Encoding": "gzip"}
        via, direct = _http(f"{base}/index.html", gz), _http(f"http://127.0.0.1:{front.server.get_port()}/index.html", gz)
        r["asset"] = {"status": via["status"], "same_as_viser": via["data"] == direct["data"] and len(via["data"]) > 1000,
                      "missing": _http(f"{base}/no-such-file.js", {"Cookie": cookie})["status"]}
        r["asset_no_token"] = _report(_http(f"{base}/index.html"))
        try:
            socket.create_connection((HOST, front.server.get_port()), timeout=5).close()
            r["viser_on_host"] = "connected"
        except OSError:
            r["viser_on_host"] = "refused"
        asyncio.run(_websockets(r, f"ws://{HOST}:{front.proxy.port}", cookie, session, studio))
        warnings: list[str] = []
        open_front = auth.open_front(HOST, 8090, None, no_token=True, env={}, warn=warnings.append)
        try:
            r["no_token_mode"] = {"status": _http(f"http://{HOST}:{open_front.server.get_port()}/")["status"],
                                  "warning": " ".join(warnings)}
        finally:
            open_front.server.stop()
    finally:
        studio.stop()
        front.stop()
    r["errors"] = studio.errors
    r["access_log"] = lines
    out.write_text(json.dumps(r, default=str))


def child_app(out: Path) -> None:
    sys.path.insert(0, str(HERE))
    from scene_utils import make_scene

    data = out.parent / "scene"
    make_scene(data, n_views=6, size=32)
    env = dict(os.environ, **{auth.TOKEN_ENV: "from-the-environment"})
    cmd = [sys.executable, str(ROOT / "app.py"), str(data), "--preset", "fast", "--holdout", "0", "--host", HOST,
           "--port", "8080", "--run-dir", str(out.parent / "run"), "--set", "init.kind=sphere", "init.sphere_subdivisions=2"]
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    r: dict = {"printed": 0, "url": None}
    seen: list[str] = []
    try:
        for line in p.stdout:
            seen.append(line)
            if "?token=" in line:
                r["printed"] += 1
            if line.startswith("studio running at "):
                r["url"] = line.split()[3]
                break
        if r["url"] is None:
            raise SystemExit("app.py printed no URL:\n" + "".join(seen[-40:]))
        base = r["url"].split("/?")[0]
        r["no_token"] = _http(base + "/")["status"]
        r["token"] = _http(r["url"])["status"]
    finally:
        p.send_signal(signal.SIGINT)
        rest, _ = p.communicate(timeout=120)
        seen.append(rest)
    r["printed"] += rest.count("?token=")
    r["exit"] = p.returncode
    r["output"] = "".join(seen)[-3000:]
    out.write_text(json.dumps(r))


if __name__ == "__main__" and sys.argv[1:2] == ["--child"]:
    sys.path.insert(0, str(HERE))
    kind, path = sys.argv[2], Path(sys.argv[3])
    {"studio": child_studio, "app": child_app}[kind](path)
