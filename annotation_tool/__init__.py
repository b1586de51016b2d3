"""``bddmap review``: LabelMe 6.3.1 extended for reviewing a clip's pixel map.

* ``annotation_tool.logic``  -- Qt-free: files, georeference, frame lookup, saving.
* ``annotation_tool.app``    -- the LabelMe window (a thin subclass) and ``run_review``.
* ``annotation_tool.viewer`` -- the non-modal camera-frame viewer.

How a person uses it, and the files it writes: ``data_spec/review.md``.
"""

from .logic import FrameHit, FrameLocator, MapView, ReviewSession, SaveResult, open_review, save_review

__all__ = ["FrameHit", "FrameLocator", "MapView", "ReviewSession", "SaveResult", "open_review", "save_review"]
