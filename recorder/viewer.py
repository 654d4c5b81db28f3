"""The rerun viewer as a process: is there a display, where the rerun CLI is,
and its web viewer served on loopback (command, address, the ssh forward,
waiting for its ports)."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.parse
from pathlib import Path

from dbmc.errors import DbmcError


def has_display() -> bool:
    return sys.platform in ("darwin", "win32") or bool(
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    )


def rerun_cli() -> str:
    exe = Path(sys.executable).parent / "rerun"
    found = str(exe) if exe.exists() else shutil.which("rerun")
    if not found:
        raise DbmcError("the rerun CLI is not installed; pip install rerun-sdk")
    return found


def web_viewer_cmd(grpc_port: int, web_port: int, *files: str) -> list[str]:
    """The rerun CLI serving the web viewer on loopback (the SDK's web server
    would bind every interface), optionally on ``files``."""
    return [
        rerun_cli(),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--port",
        str(grpc_port),
        "--web-viewer-port",
        str(web_port),
        *files,
    ]


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The address that opens the web viewer *on the recording*: the bare
    ``http://127.0.0.1:WEB/`` shows rerun's welcome screen, the viewer only
    connects to the gRPC server named in its ``url`` parameter (percent-encoded,
    or the ``+`` of ``rerun+http`` would read as a space)."""
    grpc = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    return f"http://127.0.0.1:{web_port}/?url={grpc}"


def ssh_hint(web_port: int, grpc_port: int) -> str:
    """Both ports bind 127.0.0.1 only; from another machine the browser needs
    the page (web port) and the data (gRPC port) forwarded."""
    return (
        f"from another machine: ssh -L {web_port}:127.0.0.1:{web_port} "
        f"-L {grpc_port}:127.0.0.1:{grpc_port} THIS_HOST, then open the same URL there"
    )


def wait_port(port: int, proc: subprocess.Popen[bytes], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DbmcError(f"{what} exited with status {proc.returncode}; is port {port} already in use?")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.05)
    raise DbmcError(f"{what} did not listen on 127.0.0.1:{port} within {timeout:g} s")
