"""``ndmpc replay``: a recording (or a live stream) in the Rerun viewer, native or in a browser.

The web viewer alone opens on Rerun's welcome screen; the recording loads only from a URL that
names the viewer's gRPC server (``...?url=rerun+http://HOST:GRPC/proxy``). So ``replay --web``
serves that viewer on an internal port and answers the port the user opens (9090 by default)
with a redirect to exactly that URL, built from the host name the browser used (it works
through Docker's published ports too). It prints the URL, opens it where a browser can be
opened, binds 127.0.0.1 unless told otherwise, and hands SIGTERM/SIGINT to the viewer (which
dies with it in any case: ``PR_SET_PDEATHSIG``). The native viewer is exec'd: signals reach it
directly.
"""

from __future__ import annotations

import contextlib
import ctypes
import http.server
import importlib.util
import os
import signal
import subprocess
import sys
import threading
import time
import urllib.parse
import webbrowser
from dataclasses import dataclass
from pathlib import Path

from ndmpc.errors import UserError

_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class WebOptions:
    """Where ``replay --web`` serves.

    Attributes
    ----------
    port : the port to open in a browser (it redirects to the viewer with the recording).
    bind : the address every server listens on (127.0.0.1: this machine only).
    viewer_port, grpc_port : the web viewer's own port and its gRPC server's (0: a free one).
    open_browser : open the URL in a browser when one can be opened here.
    """

    port: int = 9090
    bind: str = "127.0.0.1"
    viewer_port: int = 0
    grpc_port: int = 9876
    open_browser: bool = True


def _rerun() -> list[str]:
    """The Rerun viewer binary that ships in the rerun-sdk wheel, run directly: ``python -m
    rerun`` would put a Python process between us and it that passes signals on to nobody."""
    spec = importlib.util.find_spec("rerun_cli")
    binary = Path(spec.origin).parent / "rerun" if spec is not None and spec.origin else None
    if binary is None or not binary.exists():
        raise UserError(
            "replay: the Rerun viewer binary (package rerun-sdk, module rerun_cli) is missing; "
            "reinstall ndmpc's dependencies"
        )
    return [str(binary)]


def viewer_url(host: str, viewer_port: int, grpc_port: int) -> str:
    """The web viewer's URL that loads what its gRPC server holds."""
    source = f"rerun+http://{host}:{grpc_port}/proxy"
    return f"http://{host}:{viewer_port}/?url={urllib.parse.quote(source, safe='')}"


def wait_until_complete(recording: Path, timeout_s: float, *, poll_s: float = 1.0) -> None:
    """Wait until ``recording`` exists and passes ``rerun rrd verify`` (its writer has finished)."""
    deadline = time.monotonic() + timeout_s
    while True:
        if recording.exists():
            check = subprocess.run([*_rerun(), "rrd", "verify", str(recording)], capture_output=True, timeout=120)
            if check.returncode == 0:
                return
        if time.monotonic() > deadline:
            raise UserError(f"replay --wait: {recording} was not a complete recording within {timeout_s:.0f} s")
        time.sleep(poll_s)


def replay_native(recording: Path) -> int:
    """The native viewer, in place of this process (signals go straight to it)."""
    binary = _rerun()[0]
    os.execv(binary, [binary, str(recording)])
    return 0  # not reached


def _die_with_parent() -> None:
    """In the viewer's process: receive SIGTERM when ``replay`` dies, however it dies."""
    with contextlib.suppress(OSError, AttributeError):  # not Linux: the forwarded signals still stop it
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


def _redirect_server(options: WebOptions, viewer_port: int) -> http.server.ThreadingHTTPServer:
    class Redirect(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            host = (self.headers.get("Host") or options.bind).rsplit(":", 1)[0] or "127.0.0.1"
            self.send_response(302)
            self.send_header("Location", viewer_url(host, viewer_port, options.grpc_port))
            self.end_headers()

        def log_message(self, *_args) -> None:  # quiet: the viewer's own log is enough
            pass

    try:
        return http.server.ThreadingHTTPServer((options.bind, options.port), Redirect)
    except OSError as err:
        raise UserError(
            f"replay --web: cannot listen on {options.bind}:{options.port} ({err.strerror}); pick another --port"
        ) from None


def replay_web(recording: Path | None, options: WebOptions) -> int:
    """Serve ``recording`` (or, with None, a live stream SDKs connect to at the gRPC port) in
    the web viewer until SIGTERM/SIGINT; returns the viewer's exit code."""
    from ndmpc.bus.session import free_tcp_port

    viewer_port = options.viewer_port or free_tcp_port(options.bind if options.bind != "0.0.0.0" else "127.0.0.1")
    cmd = [
        *_rerun(),
        *([str(recording), "--web-viewer"] if recording is not None else ["--serve-web"]),
        "--web-viewer-port",
        str(viewer_port),
        "--port",
        str(options.grpc_port),
        "--bind",
        options.bind,
    ]
    server = _redirect_server(options, viewer_port)
    viewer = subprocess.Popen(cmd, preexec_fn=_die_with_parent)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    shown = "127.0.0.1" if options.bind in ("0.0.0.0", "::") else options.bind
    url = f"http://{shown}:{options.port}"
    what = (
        f"{recording}"
        if recording is not None
        else f"the live stream (connect with rerun+http://{shown}:{options.grpc_port}/proxy)"
    )
    print(
        f"ndmpc replay: {what} at {url} (the viewer itself: {viewer_url(shown, viewer_port, options.grpc_port)})",
        flush=True,
    )
    if options.open_browser and _can_open_browser():
        webbrowser.open(url)

    def forward(signum, _frame) -> None:
        if viewer.poll() is None:
            viewer.send_signal(signum)

    for s in (signal.SIGTERM, signal.SIGINT):
        signal.signal(s, forward)
    try:
        rc = viewer.wait()
        return 128 - rc if rc < 0 else rc  # killed by a signal: shell style
    finally:
        server.shutdown()
        server.server_close()


def _can_open_browser() -> bool:
    """Whether a browser can show a page here (a desktop session, or macOS/Windows)."""
    if sys.platform in ("darwin", "win32"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
