"""The LabelMe 6.3.1 window of ``bddmap review``: a thin subclass of ``labelme.app.MainWindow``.

What it adds to LabelMe (everything else is LabelMe's own, configured through its
``config_overrides``: the three classes with fixed colours, exact label
validation, autosave):

* **Show camera frame** -- in the canvas's right-click menu (at the clicked point)
  and as the shortcut ``F`` (at the mouse pointer): opens the non-modal
  ``FrameViewer`` with the frame that saw that ground point
  (``annotation_tool.frames.FrameLocator``).
* **Save annotation.json** (``Ctrl+S``): the LabelMe document is converted into the
  clip's ``annotation.json`` (``session.save_review``: validated, previous version kept in
  ``review/history/``).  Closing the window does the same.

The four overridden methods are guards, so LabelMe can never write outside the
review's own file: ``save_labels`` (every LabelMe save, autosave included, goes to
``review/labelme.json``, atomically, whatever path LabelMe computed; LabelMe's default
for ``pixelmap.png`` would be the georeference ``pixelmap.json``),
``current_label_file_path`` and ``delete_file`` (LabelMe's "delete label file" would
otherwise delete ``pixelmap.json``), and ``closeEvent`` (save on close).  Actions that
would open other images or save elsewhere are hidden, and so are the widgets that do nothing
here (LabelMe's AI-assisted annotation boxes, its Flags dock).  The window opens at the size
it was last closed at (``QSettings("bddmap", "review")``), the first time at 90 % of the
screen.  Before any window, :func:`check_platform` starts Qt in a child process: a platform
plugin that cannot load (missing X11 libraries) is one line naming them, not Qt's abort.  Written against labelme 6.3.1
(``pyproject.toml`` pins it); besides those methods it touches these 6.3.1 internals:
``_canvas_widgets.canvas`` (its ``menus[0]``, ``mouse_moved``, ``scale``, ``pixmap``),
``_actions`` (to hide actions), ``_docks.file_dock`` / ``flag_dock``, ``_ai_annotation`` /
``_ai_text`` (the AI boxes, hidden), ``_menus.file`` and ``_label_file_path``; ``tests/test_review_gui.py`` exercises every one of them,
including that ``mapview.image_from_widget`` equals the canvas's own mapping.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import threading
from pathlib import Path

from labelme import utils as labelme_utils
from labelme.app import MainWindow
from loguru import logger  # labelme's logger
from PyQt5 import QtCore, QtGui, QtWidgets

from bddmap.core.errors import BddmapError
from bddmap.core.io import atomic_path

from labelme.widgets.label_list_widget import format_shape_label

from .documents import DOUBTFUL, DRAW_MODES, labelme_config, record_confidence
from .frames import FrameLocator
from .mapview import image_from_widget, world_from_view_point
from .session import ReviewSession, SaveResult, open_review, save_review
from .viewer import FrameViewer

#: LabelMe actions hidden in the review (they open other images or write other files).
HIDDEN_ACTIONS = ("open", "open_dir", "open_next_img", "open_prev_img", "close", "delete_file", "save", "save_as",
                  "save_auto", "change_output_dir", "save_with_image_data", "toggle_keep_prev_mode")
SHOW_FRAME_SHORTCUT = "F"
SAVE_SHORTCUT = "Ctrl+S"
#: the share of the screen's available area a first window takes (later: the size it was closed at)
SCREEN_SHARE = 0.9
#: where the review window's geometry is kept (QSettings; LabelMe keeps its own under "labelme")
SETTINGS = ("bddmap", "review")
GEOMETRY_KEY = "window/geometry"


class _SaveFailed(Exception):
    pass


class ReviewWindow(MainWindow):
    """LabelMe on a review session (``session.open_review``), with the camera-frame viewer."""

    def __init__(self, session: ReviewSession, locator: FrameLocator | None = None):
        self.session = session
        self._pending = False
        self._context_pos: tuple[float, float] | None = None
        self._hover_pos: tuple[float, float] | None = None
        self._locator = locator
        self._locator_error: str | None = None
        self._locator_thread: threading.Thread | None = None
        self.viewer: FrameViewer | None = None
        overrides = labelme_config()
        overrides["shortcuts"] = {"save": None}  # Ctrl+S is "Save annotation.json"
        super().__init__(config_file=None, config_overrides=overrides, file_or_dir=str(session.labelme_path))
        self._setup_review()
        if self._locator is None:
            self._locator_thread = threading.Thread(target=self._load_locator, daemon=True)
            self._locator_thread.start()

    # ------------------------------------------------------------------ set-up
    def _setup_review(self) -> None:
        canvas = self._canvas_widgets.canvas
        self.setWindowTitle(f"bddmap review - {self.session.clip_id}")
        self.setAcceptDrops(False)
        self._docks.file_dock.hide()
        hidden = {getattr(self._actions, name) for name in HIDDEN_ACTIONS}
        hidden |= {a for mode, a in self._actions.draw if mode not in DRAW_MODES}
        for a in hidden:
            a.setVisible(False)
            a.setEnabled(False)
        for bar in self.findChildren(QtWidgets.QToolBar):
            for wa in bar.actions():
                w = bar.widgetForAction(wa)
                if isinstance(w, QtWidgets.QToolButton) and w.defaultAction() in hidden:
                    wa.setVisible(False)
        self._actions.save_auto.setChecked(True)
        self._hide_unused_widgets()

        self.show_frame_menu_action = QtWidgets.QAction(f"Show camera frame\t{SHOW_FRAME_SHORTCUT}", self)
        self.show_frame_menu_action.setStatusTip("open the camera frame that saw this ground point")
        self.show_frame_menu_action.triggered.connect(lambda: self.show_frame_at(self._context_pos))
        self.show_frame_action = QtWidgets.QAction("Show camera frame at the pointer", self)
        self.show_frame_action.setShortcut(SHOW_FRAME_SHORTCUT)
        self.show_frame_action.triggered.connect(lambda: self.show_frame_at(self._hover_pos))
        self.save_annotation_action = QtWidgets.QAction("Save annotation.json", self)
        self.save_annotation_action.setIcon(labelme_utils.new_icon("phosphor/floppy-disk.svg"))
        self.save_annotation_action.setIconText("Save\nannotation")
        self.save_annotation_action.setShortcut(SAVE_SHORTCUT)
        self.save_annotation_action.setStatusTip("convert the review into the clip's annotation.json")
        self.save_annotation_action.triggered.connect(self.save_annotation)

        menu = canvas.menus[0]
        first = menu.actions()[0] if menu.actions() else None
        menu.insertAction(first, self.show_frame_menu_action)
        if first is not None:
            menu.insertSeparator(first)
        review_menu = self.menuBar().addMenu("&Review")
        review_menu.addAction(self.save_annotation_action)
        review_menu.addAction(self.show_frame_action)
        self._menus.file.insertAction(self._menus.file.actions()[0], self.save_annotation_action)
        self.addAction(self.show_frame_action)
        self.addAction(self.save_annotation_action)
        for bar in self.findChildren(QtWidgets.QToolBar):
            if bar.windowTitle() == "Tools":
                bar.addAction(self.save_annotation_action)

        canvas.installEventFilter(self)
        canvas.mouse_moved.connect(self._on_mouse_moved)
        self.state_label = QtWidgets.QLabel()
        self.statusBar().addPermanentWidget(self.state_label)
        self._set_pending(self.session.recovered)
        for note in self.session.notes:
            self.show_status_message(note, 10000)
        self._place_window()

    # ---- confidence: the pre-annotations' confidence in the label list, yellow vertices on doubtful ones
    @staticmethod
    def confidence_of(shape) -> float:
        """The bddmap confidence of a LabelMe ``Shape`` (1 for one drawn here)."""
        return record_confidence((shape.other_data or {}).get("bddmap"))

    def add_label(self, shape) -> None:
        super().add_label(shape)
        c = self.confidence_of(shape)
        if c < 1.0:  # LabelMe's own text, then the confidence (the list is ordered by it: doubtful first)
            item = self._docks.label_list.find_item_by_shape(shape)
            item.setText(f"{format_shape_label(shape)}  {'(doubtful) ' if c < DOUBTFUL else ''}{c:.2f}")

    def _update_shape_color(self, shape) -> None:
        super()._update_shape_color(shape)
        if self.confidence_of(shape) < DOUBTFUL:
            shape.vertex_fill_color = QtGui.QColor(255, 210, 0)

    def _hide_unused_widgets(self) -> None:
        """LabelMe's AI-assisted annotation boxes (disabled without a model) and its Flags dock (the
        review has no flags) take space and do nothing here: hidden, with their View-menu entries."""
        ai = {self._ai_annotation, self._ai_text}
        for bar in self.findChildren(QtWidgets.QToolBar):
            for wa in bar.actions():
                if isinstance(wa, QtWidgets.QWidgetAction) and wa.defaultWidget() in ai:
                    wa.setVisible(False)
        for w in ai:
            w.hide()
        self._docks.flag_dock.hide()
        self._docks.flag_dock.toggleViewAction().setVisible(False)
        self._docks.file_dock.toggleViewAction().setVisible(False)

    def _place_window(self) -> None:
        """The size and place the window was last closed at (``SETTINGS``), when that is on a screen
        still connected; else ``SCREEN_SHARE`` of the screen's available area, centred."""
        saved = QtCore.QSettings(*SETTINGS).value(GEOMETRY_KEY)
        if isinstance(saved, QtCore.QByteArray) and self.restoreGeometry(saved) and any(
                s.availableGeometry().intersects(self.frameGeometry()) for s in QtWidgets.QApplication.screens()):
            return
        screen = QtWidgets.QApplication.screenAt(self.frameGeometry().center()) or QtWidgets.QApplication.primaryScreen()
        if screen is None:
            return
        avail = screen.availableGeometry()
        w, h = int(avail.width() * SCREEN_SHARE), int(avail.height() * SCREEN_SHARE)
        self.resize(w, h)
        self.move(avail.x() + (avail.width() - w) // 2, avail.y() + (avail.height() - h) // 2)

    def _load_locator(self) -> None:
        try:
            self._locator = FrameLocator.from_clip(self.session.clip.root)
        except BddmapError as e:
            self._locator_error = str(e)

    def locator(self) -> FrameLocator | None:
        """The clip's frame locator (loaded in the background at start)."""
        if self._locator is None and self._locator_thread is not None:
            self._locator_thread.join()
        return self._locator

    # ------------------------------------------------------------------ pointer
    def eventFilter(self, obj: QtCore.QObject, event: QtCore.QEvent) -> bool:
        canvas = self._canvas_widgets.canvas
        if obj is canvas and event.type() == QtCore.QEvent.MouseButtonPress and event.button() == QtCore.Qt.RightButton:
            self._context_pos = self.image_pos(event.localPos())
        return super().eventFilter(obj, event)

    def image_pos(self, widget_pos: QtCore.QPointF) -> tuple[float, float]:
        """LabelMe image coordinates of a canvas widget position."""
        c = self._canvas_widgets.canvas
        return image_from_widget(widget_pos.x(), widget_pos.y(), c.scale, (c.width(), c.height()),
                                 (c.pixmap.width(), c.pixmap.height()))

    def _on_mouse_moved(self, pos: QtCore.QPointF) -> None:
        self._hover_pos = (pos.x(), pos.y())

    # ------------------------------------------------------------------ the frame viewer
    def show_frame_at(self, image_pos: tuple[float, float] | None) -> FrameViewer | None:
        """Open (or update) the viewer for LabelMe image point ``image_pos``."""
        if image_pos is None:
            self.show_status_message("Point at the map first (right-click a point, or press F over it).", 5000)
            return None
        locator = self.locator()
        if locator is None:
            self._warn("Camera frames unavailable", f"Cannot look up camera frames: {self._locator_error}")
            return None
        xy = world_from_view_point(self.session.view, *image_pos)
        hit = locator.lookup(xy)
        if self.viewer is None:
            self.viewer = FrameViewer(locator, self)
        self.viewer.show_hit(hit)
        self.viewer.show()
        self.viewer.raise_()
        msg = f"world ({xy[0]:.2f}, {xy[1]:.2f}) m: " + (f"frame {hit.frame}" if hit.frame is not None else "no frame")
        self.show_status_message(msg, 5000)
        return self.viewer

    # ------------------------------------------------------------------ saving (guards)
    def save_labels(self, label_path: str) -> bool:  # noqa: ARG002 - LabelMe's path is ignored on purpose
        """Every LabelMe save goes to ``review/labelme.json``, atomically."""
        target = self.session.labelme_path
        try:
            with atomic_path(target) as tmp:
                if not super().save_labels(str(tmp)):
                    raise _SaveFailed
        except _SaveFailed:
            return False
        self._label_file_path = str(target)
        self._set_pending(True)
        return True

    def current_label_file_path(self) -> str:
        return str(self.session.labelme_path)

    def delete_file(self) -> None:
        self.show_status_message("Deleting files is disabled in bddmap review.", 5000)

    def save_annotation(self) -> SaveResult:
        """Write the current shapes to ``review/labelme.json`` and convert them into
        ``annotation.json``."""
        if not self.save_labels(str(self.session.labelme_path)):
            res = SaveResult(ok=False, error="could not write review/labelme.json")
        else:
            res = save_review(self.session)
        if res.ok:
            self._set_pending(False)
            if res.changed:
                kept = f"; previous version kept as {res.backup.relative_to(self.session.clip.root)}" if res.backup else ""
                self.show_status_message(f"Saved {res.elements} elements to annotation.json{kept}", 8000)
                if res.changed_on_disk:
                    self._warn("annotation.json had changed on disk",
                               "annotation.json was changed by something else while this review was open "
                               "(a hand edit, bddmap import-labelme). Your review replaced it; the version "
                               f"it replaced is kept as {res.backup.relative_to(self.session.clip.root)}.")
            else:
                self.show_status_message("annotation.json is up to date", 5000)
        else:
            self._warn("Not saved to annotation.json",
                       f"{res.error}\n\nYour edits are kept in review/labelme.json; fix the shape and save again.")
        return res

    def _set_pending(self, pending: bool) -> None:
        self._pending = pending
        if getattr(self, "state_label", None) is not None:
            if pending:
                text = "annotation.json: unsaved edits (autosaved in review/labelme.json)"
            elif self.session.clip.exists("annotation"):
                text = "annotation.json: up to date"
            else:
                text = "annotation.json: not written yet"
            self.state_label.setText(text)

    @property
    def pending(self) -> bool:
        return self._pending

    def closeEvent(self, event: QtGui.QCloseEvent) -> None:
        super().closeEvent(event)  # LabelMe's own prompt (autosave: none) and window settings
        if not event.isAccepted():
            return
        if self._pending:
            res = self.save_annotation()
            if not res.ok and not self._confirm_close_unsaved(res):
                event.ignore()
                return
        QtCore.QSettings(*SETTINGS).setValue(GEOMETRY_KEY, self.saveGeometry())
        self.shutdown()

    def shutdown(self) -> None:
        """Close the viewer and the video; wait for the background loader (a thread still
        inside OpenCV when the interpreter exits aborts the process)."""
        if self.viewer is not None:
            self.viewer.close()
        if self._locator_thread is not None:
            self._locator_thread.join()
        if self._locator is not None:
            self._locator.close()

    # ------------------------------------------------------------------ dialogs (replaceable in tests)
    def _warn(self, title: str, text: str) -> None:
        QtWidgets.QMessageBox.warning(self, title, text)

    def _confirm_close_unsaved(self, res: SaveResult) -> bool:
        answer = QtWidgets.QMessageBox.question(
            self, "Close without annotation.json?",
            f"The review could not be saved to annotation.json:\n{res.error}\n\n"
            "Close anyway? Your edits stay in review/labelme.json and are reopened next time.",
            QtWidgets.QMessageBox.Close | QtWidgets.QMessageBox.Cancel, QtWidgets.QMessageBox.Cancel)
        return answer == QtWidgets.QMessageBox.Close


# =========================================================================== entry point
def _check_display() -> None:
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY") or os.environ.get("QT_QPA_PLATFORM")
    ):
        raise BddmapError("no display: run it on a desktop (DISPLAY or WAYLAND_DISPLAY is unset); "
                          "`bddmap review --prepare-only` writes review/labelme.json without a window")


#: what installs the X11 (xcb) platform's system libraries on Debian / Ubuntu
DESKTOP_DEPS = "sudo bash scripts/ci_system_deps.sh --desktop"
#: the child process of :func:`check_platform`: starts a QApplication and exits
_PROBE = "import sys; from PyQt5.QtWidgets import QApplication; app = QApplication(sys.argv[:1]); sys.exit(0)"


def _default_platform() -> str:
    return {"darwin": "cocoa", "win32": "windows"}.get(sys.platform, "xcb")


def missing_libraries(platform: str) -> list[str]:
    """System libraries the Qt platform plugin ``platform`` links and the system lacks (``ldd``'s
    "not found", Linux only; [] when that cannot be told)."""
    plugin = Path(QtCore.QLibraryInfo.location(QtCore.QLibraryInfo.PluginsPath)) / "platforms" / f"libq{platform}.so"
    ldd = shutil.which("ldd")
    if not (sys.platform.startswith("linux") and ldd and plugin.is_file()):
        return []
    try:
        out = subprocess.run([ldd, str(plugin)], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.TimeoutExpired):
        return []
    return sorted({m.group(1) for m in re.finditer(r"^\s*(\S+) => not found", out, re.M)})


def _qt_reason(stderr: str) -> str:
    """Qt's own words (its ``qt.qpa`` lines and the available plugins), on one line."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    said = [ln.split(": ", 1)[-1] for ln in lines if ln.startswith("qt.qpa")]
    avail = [ln for ln in lines if ln.startswith("Available platform plugins")]
    text = "; ".join(said[:2] + avail[:1]) or (lines[-1] if lines else "no message")
    return text.rstrip(".")


def check_platform(env: dict | None = None, timeout: float = 60.0) -> None:
    """Start a QApplication in a child process with the same environment (``QT_QPA_PLATFORM``,
    ``DISPLAY``): a platform plugin that cannot load makes Qt abort the whole process (exit 134),
    so the review finds out first, and raises one-line :class:`BddmapError` naming what is missing
    (the plugin's system libraries, with the command that installs them) or what Qt said."""
    env = dict(os.environ if env is None else env)
    try:
        r = subprocess.run([sys.executable, "-c", _PROBE], env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise BddmapError(f"Qt did not start a window within {timeout:.0f} s (is the display {env.get('DISPLAY')!r} "
                          "answering?); `bddmap review --prepare-only` works without a window") from None
    if r.returncode == 0:
        return
    platform = env.get("QT_QPA_PLATFORM") or _default_platform()
    platform = platform.split(":", 1)[0]
    missing = missing_libraries(platform)
    if missing:
        raise BddmapError(f"the Qt platform plugin {platform!r} cannot load: the system lacks {', '.join(missing)}; "
                          f"install them with `{DESKTOP_DEPS}` (Debian/Ubuntu), or use `bddmap review --prepare-only`")
    hint = f"; if system libraries are missing: `{DESKTOP_DEPS}`" if platform == "xcb" else ""
    raise BddmapError(f"the Qt platform plugin {platform!r} does not start (Qt: {_qt_reason(r.stderr)}){hint}; "
                      "`bddmap review --prepare-only` works without a window")


def _quiet_labelme() -> None:
    logger.remove()
    logger.add(sys.stderr, level="WARNING")


def run_review(clip_dir, max_side: int | None = None, max_pixels: int | None = None, quiet: bool = False) -> int:
    """Open the review window on a clip folder and run until it is closed."""
    kwargs = {k: v for k, v in (("max_side", max_side), ("max_pixels", max_pixels)) if v is not None}
    session = open_review(clip_dir, **kwargs)
    _check_display()
    if QtWidgets.QApplication.instance() is None:
        check_platform()
    if not quiet:
        for note in session.notes:
            print(f"{session.clip_id}: {note}")
        print(f"{session.clip_id}: reviewing {session.opened_from} in {Path(session.labelme_path)}")
    _quiet_labelme()
    app = QtWidgets.QApplication.instance() or QtWidgets.QApplication([sys.argv[0]])
    app.setApplicationName("bddmap review")
    win = ReviewWindow(session)
    win.show()
    win.raise_()
    rc = app.exec_()
    win.shutdown()
    if not quiet:
        if win.pending:
            state = "unsaved edits kept in review/labelme.json (reopened next time)"
        elif session.clip.exists("annotation"):
            state = f"{session.clip.path('annotation')} is up to date"
        else:
            state = "no edits; nothing saved"
        print(f"{session.clip_id}: {state}")
        for kept in session.backups:
            print(f"{session.clip_id}: the annotation.json it replaced is kept as {kept}")
    return int(rc)
