"""Headless Chromium: render an HTML page (a meshcat replay) to a PNG screenshot."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

from ..exceptions import BackendNotInstalledError, InvalidInputError, ViewerError

#: Executable names tried in turn (Debian's package installs ``chromium``).
CHROMIUM_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
#: Environment variable naming a Chromium executable explicitly.
CHROMIUM_ENV = "CONSTRAINED_SERVO_CHROMIUM"
INSTALL_HINT = (
    "install Chromium (Debian/Ubuntu: 'sudo apt-get install -y chromium') or set "
    f"{CHROMIUM_ENV} to a Chromium/Chrome executable"
)

#: The flags every run uses: headless, no sandbox (containers), no GPU, no network chatter.
BASE_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-default-apps",
    "--disable-extensions",
    "--no-first-run",
    "--no-default-browser-check",
    "--mute-audio",
    "--hide-scrollbars",
    # WebGL without a GPU: SwiftShader, the software renderer bundled with Chromium.
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    # Offline: no host name resolves, so a page that needs the internet fails visibly.
    "--host-resolver-rules=MAP * ~NOTFOUND",
)


def find_chromium() -> str | None:
    """Path of a Chromium executable, or None (honours ``CONSTRAINED_SERVO_CHROMIUM``)."""
    explicit = os.environ.get(CHROMIUM_ENV)
    if explicit:
        return shutil.which(explicit) or (explicit if Path(explicit).is_file() else None)
    for name in CHROMIUM_NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


def screenshot_html(
    html_path: str | Path,
    png_path: str | Path,
    width: int = 1280,
    height: int = 800,
    at: str | float | None = "end",
    settle_ms: int = 2000,
    timeout_s: float = 180.0,
) -> Path:
    """Open ``html_path`` in headless Chromium and save a screenshot.

    Args:
        html_path: The page (a local file).
        png_path: Output PNG (folders are created).
        width: Window width [px].
        height: Window height [px].
        at: Show the replay animation paused at this time [s] or ``"end"`` (the page's
            ``#t=`` fragment); None lets it play (slow: every frame is rendered in software).
        settle_ms: Virtual time given to the page before the screenshot [ms]
            (page load, mesh parsing and the replay animation run in virtual time).
        timeout_s: Wall-clock limit [s]; the browser is killed beyond it.

    Returns:
        The PNG path.

    Raises:
        BackendNotInstalledError: no Chromium found.
        ViewerError: Chromium failed or wrote no image.
    """
    src = Path(html_path).resolve()
    if not src.is_file():
        raise InvalidInputError(f"no such HTML file: {src}")
    if width < 16 or height < 16:
        raise InvalidInputError(f"window size must be at least 16x16 px, got {width}x{height}")
    exe = find_chromium()
    if exe is None:
        raise BackendNotInstalledError(f"no Chromium executable found; {INSTALL_HINT}")
    out = Path(png_path).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    with tempfile.TemporaryDirectory(prefix="cs-chromium-") as profile:
        cmd = [
            exe,
            *BASE_FLAGS,
            f"--user-data-dir={profile}",
            f"--window-size={int(width)},{int(height)}",
            f"--virtual-time-budget={int(settle_ms)}",
            f"--screenshot={out}",
            src.as_uri() + ("" if at is None else f"#t={_fragment_time(at)}"),
        ]
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
        )
        try:
            _, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired as e:
            raise ViewerError(f"Chromium did not finish within {timeout_s} s") from e
        finally:
            _kill_group(proc)
    if proc.returncode != 0 or not out.is_file() or out.stat().st_size == 0:
        tail = err.decode("utf-8", "replace")[-2000:]
        raise ViewerError(f"Chromium exited with {proc.returncode} and no screenshot:\n{tail}")
    return out


def page_dom(
    html_path: str | Path,
    at: str | float | None = "end",
    settle_ms: int = 2000,
    timeout_s: float = 180.0,
) -> str:
    """The page's DOM (HTML text) after its scripts ran in headless Chromium, e.g. to read
    the replay's time readout (``#cs-time``) at the instant ``at`` [s] or ``"end"``.

    Raises:
        BackendNotInstalledError: no Chromium found.
        ViewerError: Chromium failed.
    """
    src = Path(html_path).resolve()
    if not src.is_file():
        raise InvalidInputError(f"no such HTML file: {src}")
    exe = find_chromium()
    if exe is None:
        raise BackendNotInstalledError(f"no Chromium executable found; {INSTALL_HINT}")
    with tempfile.TemporaryDirectory(prefix="cs-chromium-") as profile:
        cmd = [
            exe,
            *BASE_FLAGS,
            f"--user-data-dir={profile}",
            "--window-size=640,400",
            f"--virtual-time-budget={int(settle_ms)}",
            "--dump-dom",
            src.as_uri() + ("" if at is None else f"#t={_fragment_time(at)}"),
        ]
        proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True
        )
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired as e:
            raise ViewerError(f"Chromium did not finish within {timeout_s} s") from e
        finally:
            _kill_group(proc)
    if proc.returncode != 0 or not out:
        tail = err.decode("utf-8", "replace")[-2000:]
        raise ViewerError(f"Chromium exited with {proc.returncode} and no DOM:\n{tail}")
    return out.decode("utf-8", "replace")


def _fragment_time(at: str | float) -> str:
    if at == "end":
        return "end"
    try:
        t = float(at)
    except (TypeError, ValueError) as e:
        raise InvalidInputError(f"'at' must be a time [s] >= 0 or 'end', got {at!r}") from e
    if not t >= 0.0:
        raise InvalidInputError(f"'at' must be a time [s] >= 0 or 'end', got {at!r}")
    return f"{t:g}"


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    """Kill the browser's whole process group (it was started in its own session)."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    proc.wait()
