"""Speed, thirteenth session: the template keypoints extracted in threads equal the serial ones."""

from __future__ import annotations

import pytest

from refpose_cv.errors import InputError
from refpose_cv.keypoints import TemplateKeypointCollector
from refpose_cv.selection.classical import ClassicalSelector
from refpose_cv.templates import TemplateParams, build_template_bank

from test_keypoints import _printed_box
from test_speed4 import _same_keypoints


def test_threaded_collector_gives_the_serial_keypoints(renderer):
    """Two threads (at most four renders waiting) give the serial collector's keypoints, in template order."""
    box = _printed_box()
    params = TemplateParams(n_templates=24, size=128)
    serial = TemplateKeypointCollector("sift")
    bank = build_template_bank(box, renderer, ClassicalSelector(), params, use_cache=False, on_render=serial)
    with TemplateKeypointCollector("sift", threads=2) as threaded:
        build_template_bank(box, renderer, ClassicalSelector(), params, use_cache=False, on_render=threaded)
        _same_keypoints(threaded.result(bank, box), serial.result(bank, box))
    partial = TemplateKeypointCollector("sift", threads=2)
    partial(0, renderer.render_many(box, [bank.cam_from_obj[0]], bank.K[:1], (128, 128))[0])
    assert partial.result(bank, box) is None  # not every template seen, threads stopped
    partial.close()  # twice is safe


@pytest.mark.parametrize("threads", [0, 1.5, True, "2"])
def test_collector_threads_are_validated(threads):
    with pytest.raises(InputError):
        TemplateKeypointCollector("sift", threads=threads)
