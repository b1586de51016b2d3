"""The review window (annotation_tool.app / .viewer), offscreen with pytest-qt.

A real synthetic clip folder (``reviewed_clip_dir``: truth poses and camera, the real
pixel-map stage) is opened in the LabelMe window; a right-click on a true divider
opens the camera frame that wrote that map pixel, with the marker where the true
camera sees the point.  Screenshots of the window and the viewer are written to
``$BDDMAP_TEST_ARTIFACTS`` (default ``<pytest basetemp>/review_artifacts``) for a
person to look at.
"""

from __future__ import annotations

import os

os.environ.setdefault("QT_QPA_PLATFORM", "offscreen")  # before any Qt import

import gc  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from conftest import copy_clip_dir  # noqa: E402
from PyQt5 import QtCore, QtGui, QtWidgets  # noqa: E402
from PyQt5.QtCore import Qt  # noqa: E402

from annotation_tool.documents import same_elements  # noqa: E402
from annotation_tool.mapview import image_from_widget, view_point_from_world, world_from_view_point  # noqa: E402
from annotation_tool.session import open_review  # noqa: E402
from annotation_tool.app import SCREEN_SHARE, ReviewWindow  # noqa: E402
from annotation_tool.viewer import MARKER_RGB  # noqa: E402
from bddmap.core.annotation import load_annotation  # noqa: E402

pytestmark = pytest.mark.gui


# ------------------------------------------------------------------ helpers
@pytest.fixture(autouse=True)
def _own_qsettings(tmp_path_factory):
    """LabelMe keeps window geometry in QSettings: keep the tests' out of the home folder."""
    d = tmp_path_factory.mktemp("qsettings")
    for fmt in (QtCore.QSettings.NativeFormat, QtCore.QSettings.IniFormat):
        QtCore.QSettings.setPath(fmt, QtCore.QSettings.UserScope, str(d))


#: Windows the running test opened (``_add``); see ``_windows_die_in_teardown``.
_OPENED: list = []


def _add(qtbot, win):
    qtbot.addWidget(win)
    _OPENED.append(win)
    return win


@pytest.fixture(autouse=True)
def _windows_die_in_teardown():
    """Keep every window a test opens alive until Qt itself has deleted it in teardown.

    pytest-qt holds its widgets only by weak reference, and a LabelMe window sits in
    reference cycles: after the test function returns, Python's cyclic GC could free it
    at any allocation, also inside the paint events pytest-qt still processes, deleting the
    C++ widget under its own ``paintEvent`` (a segmentation fault in ``QPainter::save``,
    seen in LabelMe's ``HTMLDelegate.paint``).  Not requesting ``qtbot`` makes this fixture
    finish after pytest-qt has closed the windows and queued their ``deleteLater``: the
    deferred deletions run here, then the Python wrappers go."""
    gc.collect()
    yield
    if QtWidgets.QApplication.instance() is not None:
        for w in _OPENED:
            w.deleteLater()  # pytest-qt closed it; a second deleteLater is harmless
        QtCore.QCoreApplication.sendPostedEvents(None, QtCore.QEvent.DeferredDelete)
        QtWidgets.QApplication.processEvents()
    _OPENED.clear()
    gc.collect()


@pytest.fixture(scope="module", autouse=True)
def _gc_inside_paint():
    """Run Python's cyclic GC inside every paint of LabelMe's label list, so that a window
    left to the GC (the failure above) crashes every run instead of one in five."""
    from labelme.widgets import label_list_widget as llw

    paint = llw.HTMLDelegate.paint

    def collecting_paint(self, painter, option, index):
        gc.collect()
        return paint(self, painter, option, index)

    llw.HTMLDelegate.paint = collecting_paint
    yield
    llw.HTMLDelegate.paint = paint


@pytest.fixture(scope="session")
def artifacts(tmp_path_factory) -> Path:
    d = Path(os.environ.get("BDDMAP_TEST_ARTIFACTS") or tmp_path_factory.getbasetemp() / "review_artifacts")
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture
def clip(tmp_path, reviewed_clip_dir):
    root, _ = reviewed_clip_dir
    return copy_clip_dir(root, tmp_path / root.name)


def _open(qtbot, clip, **limits) -> ReviewWindow:
    session = open_review(clip, **limits)
    win = _add(qtbot, ReviewWindow(session))
    win.resize(1280, 800)
    win.show()
    qtbot.waitExposed(win)
    win._label_dialog.popup = lambda *a, **k: (_ for _ in ()).throw(AssertionError("unexpected label dialog"))
    return win


def _activate(qtbot, w):
    """Shortcuts reach the active window only."""
    w.activateWindow()
    qtbot.waitUntil(w.isActiveWindow, timeout=3000)


def _canvas(win):
    return win._canvas_widgets.canvas


def _widget_pos(win, x: float, y: float) -> QtCore.QPoint:
    """Canvas widget pixel showing LabelMe image point (x, y) (inverse of image_from_widget)."""
    c = _canvas(win)
    s = c.scale
    ox = max(c.width() - c.pixmap.width() * s, 0.0) / (2 * s)
    oy = max(c.height() - c.pixmap.height() * s, 0.0) / (2 * s)
    return QtCore.QPoint(int(round((x + ox) * s)), int(round((y + oy) * s)))


def _send(widget, kind, pos: QtCore.QPoint, button=Qt.NoButton, buttons=Qt.NoButton, modifiers=Qt.NoModifier):
    ev = QtGui.QMouseEvent(kind, QtCore.QPointF(pos), widget.mapToGlobal(pos), button, buttons, modifiers)
    QtWidgets.QApplication.sendEvent(widget, ev)


def _move(widget, pos):
    _send(widget, QtCore.QEvent.MouseMove, pos)


def _click(widget, pos, button=Qt.LeftButton):
    _move(widget, pos)
    _send(widget, QtCore.QEvent.MouseButtonPress, pos, button, button)
    _send(widget, QtCore.QEvent.MouseButtonRelease, pos, button, Qt.NoButton)


def _right_click_menu_item(qtbot, win, pos: QtCore.QPoint, text: str) -> None:
    """Right-click the canvas and click ``text`` in the context menu that opens."""
    clicked = []

    def pick():
        menu = QtWidgets.QApplication.activePopupWidget()
        if menu is None:
            QtCore.QTimer.singleShot(20, pick)
            return
        action = next(a for a in menu.actions() if a.text().split("\t")[0] == text)
        clicked.append(action)
        rect = menu.actionGeometry(action)
        QtTestMouseClick(menu, rect.center())

    QtCore.QTimer.singleShot(50, pick)
    c = _canvas(win)
    _move(c, pos)
    _send(c, QtCore.QEvent.MouseButtonPress, pos, Qt.RightButton, Qt.RightButton)
    _send(c, QtCore.QEvent.MouseButtonRelease, pos, Qt.RightButton, Qt.NoButton)  # the menu runs here
    qtbot.waitUntil(lambda: bool(clicked), timeout=5000)


def QtTestMouseClick(widget, pos):  # noqa: N802 - QTest.mouseClick with a real press and release
    from PyQt5.QtTest import QTest

    QTest.mouseClick(widget, Qt.LeftButton, Qt.NoModifier, pos)


def _true_projection(synth, frame, xy):
    """Independent of bddmap.core.geometry: the true pose and camera of ``frame`` (synth truth)."""
    P = json.loads(Path(synth.poses).read_text())
    C = json.loads(Path(synth.camera).read_text())
    f = P["frames"][frame]
    dx, dy = xy[0] - f["x"], xy[1] - f["y"]
    c, s = np.cos(f["yaw"]), np.sin(f["yaw"])
    ego = np.array([c * dx + s * dy, -s * dx + c * dy, 0.0, 1.0])
    uvw = np.array(C["K"]) @ (np.array(C["camera_from_ego"]) @ ego)[:3]
    return uvw[:2] / uvw[2]


def _marker_centre(img: QtGui.QImage) -> np.ndarray:
    """Centroid (u, v) of the magenta marker pixels, OpenCV pixel-centre convention."""
    img = img.convertToFormat(QtGui.QImage.Format_RGB888)
    ptr = img.constBits()
    ptr.setsize(img.bytesPerLine() * img.height())
    a = np.frombuffer(ptr, np.uint8).reshape(img.height(), img.bytesPerLine())[:, : 3 * img.width()]
    a = a.reshape(img.height(), img.width(), 3).astype(int)
    r, g, b = MARKER_RGB
    mask = (np.abs(a[..., 0] - r) < 40) & (np.abs(a[..., 1] - g) < 40) & (np.abs(a[..., 2] - b) < 40)
    assert mask.sum() > 20, "no marker drawn"
    vs, us = np.nonzero(mask)
    return np.array([us.mean(), vs.mean()])


def _divider_point(clip, synth):
    """A point of a true divider that lies on the map, written by some frame, near the map centre."""
    truth = load_annotation(synth.map)
    m = json.loads((clip / "pixelmap.json").read_text())
    W = np.array(m["world_from_pixelmap"])
    src = cv2.imread(str(clip / "pixelmap_source.png"), cv2.IMREAD_UNCHANGED)
    best = None
    for e in truth.of_class("divider"):
        line = e.geometry
        for d in np.linspace(0, line.length, int(line.length / 0.5) + 1):
            p = np.asarray(line.interpolate(d).coords)[0]
            u, v = np.linalg.solve(W, [p[0], p[1], 1.0])[:2]
            ui, vi = int(round(u)), int(round(v))
            if not (0 <= ui < m["width"] and 0 <= vi < m["height"]) or src[vi, ui] == 65535:
                continue
            score = (u - m["width"] / 2) ** 2 + (v - m["height"] / 2) ** 2
            if best is None or score < best[0]:
                best = (score, p)
    assert best is not None
    return best[1], W, src


def _save_screens(win, viewer, artifacts, name):
    paths = []
    for what, w in (("window", win), ("viewer", viewer)):
        p = artifacts / f"{name}_{what}.png"
        assert w.grab().save(str(p))
        paths.append(p)
    print("screenshots:", *paths)
    return paths


# ------------------------------------------------------------------ tests
def test_window_shows_the_map_and_preannotations(qtbot, clip):
    win = _open(qtbot, clip)
    assert win.windowTitle().startswith("bddmap review")
    assert len(win._docks.label_list) == len(load_annotation(clip / "elements.json").elements)
    colours = {it.shape().label: it.shape().line_color.getRgb()[:3] for it in win._docks.label_list}
    assert colours == {"divider": (255, 0, 0), "boundary": (0, 0, 255)}
    assert [win._docks.unique_label_list.item(i).data(Qt.UserRole)
            for i in range(win._docks.unique_label_list.count())] == ["divider", "ped_crossing", "boundary"]
    assert win._config["validate_label"] == "exact" and win._config["auto_save"]
    menu = [a.text() for a in _canvas(win).menus[0].actions() if a.isVisible()]
    assert menu[0].startswith("Show camera frame")
    for name in ("open", "open_dir", "delete_file", "save_as", "open_next_img"):
        assert not getattr(win._actions, name).isVisible()
    assert win.show_frame_action.shortcut().toString() == "F"
    # labelme's own image -> widget mapping is the one the extension assumes
    c = _canvas(win)
    for pt in (QtCore.QPointF(10, 20), QtCore.QPointF(400.5, 300.25)):
        got = image_from_widget(pt.x(), pt.y(), c.scale, (c.width(), c.height()), (c.pixmap.width(), c.pixmap.height()))
        want = c._transform_point_widget_to_image(pt)
        assert got == pytest.approx((want.x(), want.y()))


def test_window_takes_most_of_the_screen_and_hides_what_does_nothing(qtbot, clip):
    session = open_review(clip)
    win = _add(qtbot, ReviewWindow(session))  # no resize: the window's own placement
    win.show()
    qtbot.waitExposed(win)
    avail = win.screen().availableGeometry()
    assert win.width() == pytest.approx(SCREEN_SHARE * avail.width(), abs=2)
    assert win.height() == pytest.approx(SCREEN_SHARE * avail.height(), abs=2)
    assert avail.contains(win.geometry())
    # LabelMe's AI boxes (disabled: no model) and its Flags dock are hidden, also in the View menu
    assert not win._ai_annotation.isVisible() and not win._ai_text.isVisible()
    assert not win._docks.flag_dock.isVisible() and not win._docks.flag_dock.toggleViewAction().isVisible()
    assert win._docks.label_dock.isVisible() and win._docks.shape_dock.isVisible()
    bar = next(b for b in win.findChildren(QtWidgets.QToolBar) if b.windowTitle() == "Tools")
    shown = [w for w in (bar.widgetForAction(a) for a in bar.actions() if a.isVisible()) if w is not None]
    assert shown and all(w.isVisible() for w in shown)
    assert sum(w.sizeHint().width() for w in shown) <= bar.width()  # nothing overflows into the >> menu
    # closed at another size: the next window opens at that size
    win.resize(600, 420)
    win.close()
    again = _add(qtbot, ReviewWindow(open_review(clip)))
    again.show()
    qtbot.waitExposed(again)
    assert (again.width(), again.height()) == (600, 420)


def test_right_click_on_a_divider_shows_its_source_frame(qtbot, clip, reviewed_clip_dir, artifacts):
    _, synth = reviewed_clip_dir
    p, W, src = _divider_point(clip, synth)
    win = _open(qtbot, clip)
    x, y = view_point_from_world(win.session.view, p)
    pos = _widget_pos(win, x, y)
    _right_click_menu_item(qtbot, win, pos, "Show camera frame")
    viewer = win.viewer
    assert viewer is not None and viewer.isVisible() and not viewer.isModal()
    # the point actually clicked (a whole widget pixel): world, map pixel, source frame
    cx, cy = win.image_pos(QtCore.QPointF(pos))
    xy = world_from_view_point(win.session.view, cx, cy)
    assert np.hypot(*(np.asarray(xy) - p)) < 0.1  # on the divider, within a widget pixel
    u, v = np.linalg.solve(W, [xy[0], xy[1], 1.0])[:2]
    frame = int(src[int(round(v)), int(round(u))])
    assert viewer.frame_index == frame
    assert f"Frame {frame} " in viewer.title_label.text() and "t = " in viewer.title_label.text()
    truth_uv = _true_projection(synth, frame, xy)
    assert np.hypot(*(np.asarray(viewer.marker_uv) - truth_uv)) < 2.0
    assert np.hypot(*(_marker_centre(viewer.rendered) - truth_uv)) < 2.0  # what is drawn, not only the number
    # the frame really shows a painted line there (white or yellow, brighter than asphalt)
    bgr = win.locator().read_frame(frame)
    patch = bgr[int(truth_uv[1]) - 1 : int(truth_uv[1]) + 2, int(truth_uv[0]) - 1 : int(truth_uv[0]) + 2]
    assert patch.max(axis=2).mean() > 120
    _save_screens(win, viewer, artifacts, "right_click_divider")


def test_previous_next_step_through_the_frames_that_saw_the_point(qtbot, clip, reviewed_clip_dir, artifacts):
    _, synth = reviewed_clip_dir
    p, _, _ = _divider_point(clip, synth)
    win = _open(qtbot, clip)
    viewer = win.show_frame_at(view_point_from_world(win.session.view, p))
    hit = viewer.hit
    assert hit.reason == "source" and len(hit.frames) > 3 and list(hit.frames) == sorted(hit.frames)
    start = viewer.frame_index
    assert not viewer.next_button.isEnabled() or hit.frames[-1] != start
    seen = [start]
    for _ in range(3):
        qtbot.mouseClick(viewer.prev_button, Qt.LeftButton)
        seen.append(viewer.frame_index)
    assert seen == sorted(seen, reverse=True) and len(set(seen)) == 4
    assert all(f in hit.frames for f in seen)
    f = viewer.frame_index
    assert np.hypot(*(np.asarray(viewer.marker_uv) - _true_projection(synth, f, hit.world))) < 2.0
    assert np.hypot(*(_marker_centre(viewer.rendered) - _true_projection(synth, f, hit.world))) < 2.0
    assert viewer.locator.frame_time(seen[0]) > viewer.locator.frame_time(f)
    _save_screens(win, viewer, artifacts, "previous_x3")
    qtbot.mouseClick(viewer.next_button, Qt.LeftButton)
    assert viewer.frame_index == seen[2]
    _activate(qtbot, viewer)
    qtbot.keyClick(viewer, Qt.Key_Left)
    assert viewer.frame_index == seen[3]
    qtbot.mouseClick(viewer.source_button, Qt.LeftButton)
    assert viewer.frame_index == start
    viewer.step(-1)
    # the keyboard: F at the mouse pointer (the viewer follows)
    _activate(qtbot, win)
    x, y = view_point_from_world(win.session.view, p)
    c = _canvas(win)
    _move(c, _widget_pos(win, x, y))
    qtbot.keyClick(c, Qt.Key_F)
    assert win.viewer is viewer and viewer.frame_index == start


def test_draw_a_crossing_autosaves_and_save_writes_annotation(qtbot, clip, reviewed_clip_dir):
    _, synth = reviewed_clip_dir
    georef = (clip / "pixelmap.json").read_bytes()
    win = _open(qtbot, clip)
    truth = load_annotation(synth.map).of_class("ped_crossing")[0]
    ring = np.asarray(truth.geometry.exterior.coords)[:-1]
    win._label_dialog.popup = lambda *a, **k: ("ped_crossing", {}, None, "")
    win._actions.create_mode.trigger()  # LabelMe's "Create Polygons"
    c = _canvas(win)
    pts = [_widget_pos(win, *view_point_from_world(win.session.view, q)) for q in ring]
    for q in pts:
        _click(c, q)
    _click(c, pts[0])  # back on the first vertex closes the polygon
    qtbot.waitUntil(lambda: any(it.shape().label == "ped_crossing" for it in win._docks.label_list), timeout=3000)
    # autosaved at once to review/labelme.json (not to LabelMe's default, the georeference pixelmap.json)
    draft = json.loads((clip / "review" / "labelme.json").read_text())
    assert [s["shape_type"] for s in draft["shapes"] if s["label"] == "ped_crossing"] == ["polygon"]
    assert (clip / "pixelmap.json").read_bytes() == georef
    assert win.pending and not (clip / "annotation.json").exists()
    _activate(qtbot, win)
    qtbot.keyClick(c, Qt.Key_S, Qt.ControlModifier)  # Save annotation.json
    assert (clip / "annotation.json").is_file() and not win.pending
    ann = load_annotation(clip / "annotation.json")
    assert ann.source == "review" and len(ann.elements) == len(draft["shapes"])
    xing = ann.of_class("ped_crossing")
    assert len(xing) == 1
    # each vertex where it was clicked: within a widget pixel at this zoom
    tol = 1.0 / c.scale * win.session.view.grid.resolution
    got = np.asarray(xing[0].geometry.exterior.coords)[:-1]
    assert np.abs(got - ring).max() < tol + 1e-6
    assert xing[0].geometry.intersection(truth.geometry).area > 0.9 * truth.geometry.area
    assert (clip / "pixelmap.json").read_bytes() == georef


def test_close_saves_and_keeps_the_previous_annotation(qtbot, clip, monkeypatch):
    win = _open(qtbot, clip)
    assert win.save_annotation().ok
    first = (clip / "annotation.json").read_bytes()
    item = next(iter(win._docks.label_list))
    win._canvas_widgets.canvas.select_shapes([item.shape()])
    monkeypatch.setattr(QtWidgets.QMessageBox, "warning", lambda *a, **k: QtWidgets.QMessageBox.Yes)  # LabelMe asks
    win._actions.delete.trigger()
    assert win.pending
    win.close()
    hist = list((clip / "review" / "history").glob("annotation-*.json"))
    assert len(hist) == 1 and hist[0].read_bytes() == first
    assert len(load_annotation(clip / "annotation.json").elements) == len(load_annotation(hist[0]).elements) - 1


def test_killed_session_is_recovered(qtbot, clip):
    win = _open(qtbot, clip)
    win._label_dialog.popup = lambda *a, **k: ("divider", {}, None, "")
    win._actions.create_line_strip_mode.trigger()
    c = _canvas(win)
    a, b = _widget_pos(win, 40, 40), _widget_pos(win, 120, 60)
    _click(c, a)
    _move(c, b)
    _send(c, QtCore.QEvent.MouseButtonPress, b, Qt.LeftButton, Qt.LeftButton, Qt.ControlModifier)  # Ctrl-click ends
    _send(c, QtCore.QEvent.MouseButtonRelease, b, Qt.LeftButton, Qt.NoButton)
    qtbot.waitUntil(lambda: win.pending, timeout=3000)
    n = len(win._docks.label_list)
    win.hide()  # the program dies: no closeEvent, nothing saved but the autosave
    win._pending = False
    again = open_review(clip)
    assert again.opened_from == "review/labelme.json" and any("recovered" in x for x in again.notes)
    win2 = _add(qtbot, ReviewWindow(again))
    assert len(win2._docks.label_list) == n and win2.pending  # closing it would save the recovered edits
    assert win2.save_annotation().ok
    assert len(load_annotation(clip / "annotation.json").elements) == n


def test_invalid_shape_is_reported_and_kept(qtbot, clip):
    win = _open(qtbot, clip)
    warned = []
    win._warn = lambda title, text: warned.append(text)
    win._label_dialog.popup = lambda *a, **k: ("ped_crossing", {}, None, "")
    win._actions.create_line_strip_mode.trigger()  # a crossing drawn as a line: not a valid crossing
    c = _canvas(win)
    a, b = _widget_pos(win, 40, 40), _widget_pos(win, 120, 60)
    _click(c, a)
    _move(c, b)
    _send(c, QtCore.QEvent.MouseButtonPress, b, Qt.LeftButton, Qt.LeftButton, Qt.ControlModifier)
    _send(c, QtCore.QEvent.MouseButtonRelease, b, Qt.LeftButton, Qt.NoButton)
    qtbot.waitUntil(lambda: win.pending, timeout=3000)
    res = win.save_annotation()
    assert not res.ok and "ped_crossing must be a polygon" in warned[0]
    assert not (clip / "annotation.json").exists() and win.pending
    asked = []
    win._confirm_close_unsaved = lambda r: asked.append(r) or False  # "Cancel"
    win.close()
    assert asked and win.isVisible()  # still open: nothing lost
    win._confirm_close_unsaved = lambda r: True
    win.close()
    assert not win.isVisible()
    assert json.loads((clip / "review" / "labelme.json").read_text())["shapes"][-1]["label"] == "ped_crossing"


def test_downscaled_map_keeps_the_georeference(qtbot, clip, reviewed_clip_dir, artifacts):
    _, synth = reviewed_clip_dir
    p, W, src = _divider_point(clip, synth)
    win = _open(qtbot, clip, max_side=256)
    view = win.session.view
    assert view.factor >= 3 and _canvas(win).pixmap.width() == view.grid.width
    viewer = win.show_frame_at(view_point_from_world(view, p))
    u, v = np.linalg.solve(W, [p[0], p[1], 1.0])[:2]
    assert viewer.frame_index == src[int(round(v)), int(round(u))]
    assert np.hypot(*(np.asarray(viewer.marker_uv) - _true_projection(synth, viewer.frame_index, p))) < 2.0
    assert win.save_annotation().ok
    assert same_elements(load_annotation(clip / "annotation.json"), load_annotation(clip / "elements.json"), tol=1e-6)
    _save_screens(win, viewer, artifacts, "downscaled")


@pytest.mark.slow
def test_large_map_opens_quickly(qtbot, tmp_path):
    """A 6000 x 8000 pixel map (larger than a 40 s clip's) opens in well under 5 s."""
    W, H = 6000, 8000
    root = tmp_path / "big"
    root.mkdir()
    tile = np.random.default_rng(0).integers(0, 255, (400, 600, 3), dtype=np.uint8)
    img = np.tile(tile, (H // 400, W // 600, 1))
    cv2.imwrite(str(root / "pixelmap.png"), img, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    del img
    r = 0.05
    (root / "pixelmap.json").write_text(json.dumps({
        "format": "bddmap.pixelmap", "version": 1, "clip_id": "big", "image": "pixelmap.png",
        "source_image": "pixelmap_source.png", "width": W, "height": H, "resolution": r,
        "world_from_pixelmap": [[r, 0, 0.025], [0, -r, -0.025], [0, 0, 1]],
        "geo_origin": {"latitude": 40.0, "longitude": -74.0, "height": 0.0}, "frames_written": 1,
        "source_none": 65535, "hood_rows": 0, "max_range": 22.0}))
    t = time.perf_counter()
    win = _open(qtbot, root)
    win.grab()
    seconds = time.perf_counter() - t
    print(f"6000 x 8000 map opened in {seconds:.2f} s")
    assert win.session.view.factor == 1 and _canvas(win).pixmap.width() == W
    assert seconds < 5.0
    # no trajectory: the window works, the frame lookup says why it cannot
    warned = []
    win._warn = lambda title, text: warned.append(text)
    assert win.show_frame_at((100.0, 100.0)) is None and "trajectory.json" in warned[0]


def test_the_least_confident_preannotations_come_first(qtbot, clip):
    """The label list starts with the doubtful pre-annotations and shows each one's confidence; doubtful
    shapes get yellow vertices; opening and saving without an edit changes nothing."""
    from annotation_tool.documents import DOUBTFUL

    path = clip / "elements.json"
    doc = json.loads(path.read_text())
    n = len(doc["elements"])
    assert n >= 3
    for k, e in enumerate(doc["elements"]):  # confidences that are not in file order: the last is the most doubtful
        e["confidence"] = round(0.9 - 0.8 * k / (n - 1), 3)
    path.write_text(json.dumps(doc))
    want = sorted(load_annotation(path).elements, key=lambda e: e.confidence)
    win = _open(qtbot, clip)
    items = list(win._docks.label_list)
    got = [it.shape().other_data["bddmap"]["id"] for it in items]
    assert got == [e.id for e in want]
    for it, e in zip(items, want):
        assert it.text().endswith(f"{e.confidence:.2f}")
        assert ("(doubtful)" in it.text()) == (e.confidence < DOUBTFUL)
        yellow = it.shape().vertex_fill_color.getRgb()[:3] == (255, 210, 0)
        assert yellow == (e.confidence < DOUBTFUL)
    assert any(e.confidence < DOUBTFUL for e in want) and any(e.confidence >= DOUBTFUL for e in want)
    assert win.save_annotation().ok  # the first annotation.json of the clip
    res = win.save_annotation()
    assert res.ok and not res.changed  # listed in another order than annotation.json, but the same elements
    win.close()
    again = open_review(clip)
    assert not again.recovered  # the draft, in confidence order, holds no unsaved edit
