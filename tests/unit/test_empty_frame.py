"""When a rendered frame counts as empty by mistake (renderer.empty_frame): it hit nothing, yet a
labelled model's silhouette covers part of the image."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from factory.backends.render.renderer import empty_frame


def lab(box: tuple[float, float, float, float] | None, truncation: float = 0.0) -> SimpleNamespace:
    return SimpleNamespace(amodal_box=box, truncation=truncation)


def test_a_frame_that_hit_nothing_where_a_model_lies_is_empty() -> None:
    nothing = np.full((40, 60), -1)
    assert empty_frame(nothing, [lab((10, 10, 30, 30))])
    hit = nothing.copy()
    hit[5, 5] = 3  # any body at all (the surface, a distractor): the renderer drew the frame
    assert not empty_frame(hit, [lab((10, 10, 30, 30))])


def test_no_model_in_view_or_a_sliver_of_one_leaves_an_empty_frame_as_it_is() -> None:
    nothing = np.full((40, 60), -1)
    assert not empty_frame(nothing, [])
    assert not empty_frame(nothing, [lab(None, 1.0)])  # wholly outside the image
    assert not empty_frame(nothing, [lab((0, 0, 9, 9))])  # 81 px: too few to tell
    assert not empty_frame(nothing, [lab((0, 0, 30, 30), truncation=0.995)])  # almost all of it outside
