"""Pictures of a recording for reports: Rerun's own viewer, headless (no window; software
Vulkan is enough: Debian's `mesa-vulkan-drivers`), opens the recording with its default
blueprint, moves the time cursor and paints it into a PNG.

`HeadlessViewer` is the viewer (the render test drives it too); `snapshot` is what
`fgloc snapshot` runs. The viewer's server binds to 127.0.0.1 and the viewer ends with the
`with` block.
"""

from __future__ import annotations

import io
import json
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any, NoReturn

from fgloc.core.errors import ConfigError, OutputError, RendererError, SourceError
from fgloc.viz.rerun_viz import (
    _die_with_parent,
    _free_loopback_port,
    _listening,
    _rerun_executable,
    stop_process,
)

if TYPE_CHECKING:
    from rerun.experimental import ViewerClient

START_TIMEOUT_S = 30.0
LOAD_TIMEOUT_S = 60.0
RRD_MAGIC = b"RRF2"  # the first bytes of an .rrd file
IDLE_GIVE_UP_S = 5.0  # the viewer done loading, with no recording to show, this long
STABLE_TRIES = 20
STABLE_PAUSE_S = 0.05
TIMELINES = ("time",)  # every fgloc recording's: seconds of the log's clock


@dataclass
class Timeline:
    name: str
    start_s: float
    end_s: float


class HeadlessViewer:
    """A headless Rerun viewer of `size` (width x height, logical points) on a free
    loopback port."""

    def __init__(self, size: tuple[int, int] = (1920, 1080)) -> None:
        self.size = size
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 (the viewer's output, closed in __exit__)
        self._proc: subprocess.Popen[bytes] | None = None
        self.client: ViewerClient | None = None
        self._default_blueprint: dict[str, Any] | None = None
        self.url = ""  # where an SDK streams to it

    def __enter__(self) -> HeadlessViewer:
        try:
            self._start()
        except BaseException:  # a failed or interrupted start leaves nothing running
            self.close()
            self._log.close()
            raise
        return self

    def _start(self) -> None:
        from rerun.experimental import ViewerClient

        width, height = self.size
        if width <= 0 or height <= 0:
            raise ConfigError(f"a viewer size is positive, not {width}x{height}")
        port = _free_loopback_port()
        self._proc = subprocess.Popen(
            [
                _rerun_executable(),
                "--headless",
                "--bind",
                "127.0.0.1",
                "--port",
                str(port),
                "--hide-welcome-screen",
                "--window-size",
                f"{self.size[0]}x{self.size[1]}",
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent,  # a killed fgloc takes its viewer with it
        )
        deadline = time.monotonic() + START_TIMEOUT_S
        while not _listening("127.0.0.1", port):
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self._fail("did not start")
            time.sleep(0.1)
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        self.client = ViewerClient.connect(self.url)

    def _fail(self, what: str) -> NoReturn:
        reason = self._reason()
        self.close()
        raise RendererError(f"the headless Rerun viewer {what}: {reason}")

    def _reason(self) -> str:
        """The viewer's own error line, else its exit code."""
        self._log.seek(0)
        lines = self._log.read().decode(errors="replace").splitlines()
        errors = [ln for ln in lines if "ERROR" in ln or "panicked" in ln or "No graphics" in ln]
        if errors:
            hint = " (no Vulkan driver? Debian: apt-get install mesa-vulkan-drivers)"
            return errors[-1].strip()[-300:] + (hint if "adapter" in " ".join(errors) else "")
        code = self._proc.poll() if self._proc is not None else None
        return f"exit code {code}" if code is not None else "no answer"

    def wait_for_recording(self, timeout_s: float = LOAD_TIMEOUT_S) -> Timeline:
        """The fgloc timeline of a recording streamed to the viewer (`url`), once one is."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for rec in self._client().get_state().recordings:
                for tl in rec.timelines:
                    if tl.name in TIMELINES:
                        return Timeline(tl.name, (tl.start or 0) / 1e9, (tl.end or 0) / 1e9)
            time.sleep(0.2)
        self._fail(f"received no recording in {timeout_s:g} s")

    def open(self, path: Path) -> Timeline:
        """Open a recording and wait until it has loaded; its fgloc timeline."""
        _check_recording(path)
        client = self._client()
        try:
            client.open(str(path.resolve()))
        except (RuntimeError, ConnectionError) as err:
            raise SourceError(f"{path}: the viewer cannot open it: {err}") from err
        deadline = time.monotonic() + LOAD_TIMEOUT_S
        idle_since = None  # when the viewer stopped loading without a recording to show
        while time.monotonic() < deadline:
            timeline, loading = self._loaded()
            if timeline is not None and not loading:
                return timeline
            if loading:
                idle_since = None
            elif idle_since is None:
                idle_since = time.monotonic()
            elif time.monotonic() - idle_since > IDLE_GIVE_UP_S:
                raise SourceError(
                    f"{path}: the viewer read no fgloc recording from it ({self._reason()})"
                )
            time.sleep(0.1)
        self._fail(f"did not load {path} in {LOAD_TIMEOUT_S:g} s")

    def _loaded(self) -> tuple[Timeline | None, bool]:
        """The fgloc timeline of what the viewer has open (if any), and whether it is still
        loading; a viewer that died or stopped answering fails."""
        if self._proc is not None and self._proc.poll() is not None:
            self._fail("stopped")
        try:
            state = self._client().get_state()
        except (RuntimeError, ConnectionError) as err:
            self._fail(f"did not answer ({err})")
        for rec in state.recordings:
            for tl in rec.timelines:
                if tl.name in TIMELINES and tl.end is not None:
                    timeline = Timeline(tl.name, (tl.start or 0) / 1e9, tl.end / 1e9)
                    return timeline, bool(state.loading)
        return None, bool(state.loading)

    def seek(self, timeline: str, t_s: float) -> None:
        self._client().set_time(timeline, duration=t_s, play_state="paused")

    def screenshot(self, view: str | None = None) -> bytes:
        """A PNG of the whole viewer, or of the view whose name starts with `view`, once
        it has settled: the viewer fetches a recording's chunks as it needs them, so a
        picture is done when it paints the same twice in a row."""
        previous = None
        for _ in range(STABLE_TRIES):
            png = self._paint(view)
            if previous is not None and _pixels(png) == _pixels(previous):
                return png
            previous = png
            time.sleep(STABLE_PAUSE_S)
        self._fail(f"did not settle on a picture in {STABLE_TRIES} tries")

    def _paint(self, view: str | None) -> bytes:
        client = self._client()
        for _ in range(STABLE_TRIES):  # a view's id changes when its blueprint is replaced
            view_id = self._reveal(view) if view is not None else None
            try:
                return client.take_screenshot(view_id)
            except (RuntimeError, ConnectionError) as err:
                if "not found" not in str(err):
                    self._fail(f"did not paint ({err})")
            time.sleep(STABLE_PAUSE_S)
        self._fail(f"has no view '{view}'")

    def _match(self, view: str) -> str:
        """The id of the view named `view`, else of the one name that starts with it."""
        names = {v.name: v.view_id for v in self._client().get_state().views}
        matches = [n for n in names if n == view] or [n for n in names if n.startswith(view)]
        if len(matches) != 1:
            listed = ", ".join(sorted(matches or names))
            which = "several views" if matches else "no view"
            raise ConfigError(f"{which} named '{view}…' (views: {listed})")
        return names[matches[0]]

    def _reveal(self, view: str) -> str:
        """The id of the view `view` names (`_match`), its tab brought to the front."""
        client = self._client()
        view_id = self._match(view)
        blueprint = client.get_blueprint(of="recording").blueprint
        if _front(blueprint, f"view/{view_id}"):
            client.set_blueprint(blueprint, of="recording")
        return view_id

    def narrow(self, view: str, contents: list[str], grid: bool = True) -> None:
        """Show in the view `view` names (`_match`) only the entities `contents`
        (paths, `/**` for a subtree; `- path` leaves one out), on or off the line grid;
        the rest of the recording's blueprint stays as it is (`restore` puts it back)."""
        client = self._client()
        if self._default_blueprint is None:
            self._default_blueprint = client.get_blueprint(of="recording").blueprint
        blueprint = json.loads(json.dumps(self._default_blueprint))
        view_key = f"/view/{self._match(view)}"
        blueprint[f"{view_key}/ViewContents"] = {
            "ViewContents": {"query": [_rule(p) for p in contents]}
        }
        blueprint[f"{view_key}/LineGrid3D"] = {"LineGrid3D": {"visible": grid}}
        client.set_blueprint(blueprint, of="recording")

    def show_tab(self, tab: str) -> None:
        """Bring the tab named `tab` to the front of its tab container."""
        client = self._client()
        blueprint = client.get_blueprint(of="recording").blueprint
        keys = [
            key
            for key, value in blueprint.items()
            if value.get("ContainerBlueprint", {}).get("display_name") == tab
        ]
        if not keys:
            raise ConfigError(f"no tab named '{tab}' in the recording's blueprint")
        if _front(blueprint, keys[0].lstrip("/")):
            client.set_blueprint(blueprint, of="recording")

    def restore(self) -> None:
        if self._default_blueprint is not None:
            self._client().set_blueprint(self._default_blueprint, of="recording")

    def _client(self) -> ViewerClient:
        if self.client is None:
            raise RendererError("the headless viewer is not running (use it in a `with`)")
        return self.client

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is not None:
            stop_process(proc)
        self.client = None

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
        self._log.close()


def _pixels(png: bytes) -> bytes:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as image:
        return image.convert("RGB").tobytes()


def _front(blueprint: dict[str, Any], child: str) -> bool:
    """Make every tab container above `child` (a blueprint path without its leading /)
    show the branch that holds it; whether anything changed."""
    changed = False
    while True:
        parents = [
            (key, box)
            for key, value in blueprint.items()
            if child in (box := value.get("ContainerBlueprint", {})).get("contents", [])
        ]
        if not parents:
            return changed
        key, box = parents[0]
        if box.get("container_kind") == "Tabs" and box.get("active_tab") != child:
            box["active_tab"] = child
            changed = True
        child = key.lstrip("/")


def _check_recording(path: Path) -> None:
    """A file that starts as an .rrd does (typed errors for anything else)."""
    if not path.is_file():
        raise SourceError(f"no recording {path}")
    with path.open("rb") as f:
        magic = f.read(4)
    if magic != RRD_MAGIC:
        raise SourceError(f"{path} is not a Rerun recording (.rrd)")


def _rule(path: str) -> str:
    """A view-contents rule: `+ path` unless it already says `+` or `-`."""
    return path if path[:1] in "+-" else f"+ {path}"


def snapshot(
    recording: Path,
    at_s: float,
    out: Path,
    view: str | None = None,
    size: tuple[int, int] = (1920, 1080),
) -> Timeline:
    """The default view of `recording` at log time `at_s` (or one view of it) as a PNG at
    `out`; returns the recording's timeline."""
    _check_recording(recording)
    if out.is_dir():
        raise ConfigError(f"--out {out} is a folder: name the PNG to write")
    if not out.parent.is_dir():
        raise OutputError(f"cannot write {out}: no folder {out.parent}")
    with HeadlessViewer(size) as viewer:
        timeline = viewer.open(recording)
        if not timeline.start_s <= at_s <= timeline.end_s:
            raise ConfigError(
                f"--at-s {at_s:g} is outside the recording's {timeline.name} "
                f"({timeline.start_s:g} to {timeline.end_s:g} s): give a time in it"
            )
        viewer.seek(timeline.name, at_s)
        out.write_bytes(viewer.screenshot(view))
    return timeline
