import doctest
import io

import cv2
import numpy as np
import pytest

from bddmap import pngstream
from bddmap.pngstream import PngStreamWriter


def test_doctest():
    assert doctest.testmod(pngstream).failed == 0


@pytest.mark.parametrize("channels,dtype", [(3, np.uint8), (1, np.uint8), (1, np.uint16)])
def test_strips_match_opencv_decode(channels, dtype):
    rng = np.random.default_rng(1)
    hi = 255 if dtype == np.uint8 else 65535
    shape = (37, 23, 3) if channels == 3 else (37, 23)
    img = rng.integers(0, hi + 1, size=shape).astype(dtype)
    buf = io.BytesIO()
    w = PngStreamWriter(buf, 23, 37, channels, dtype)
    for a, b in [(0, 5), (5, 6), (6, 37)]:
        w.write(img[a:b])
    w.close()
    back = cv2.imdecode(np.frombuffer(buf.getvalue(), np.uint8), cv2.IMREAD_UNCHANGED)
    assert back.dtype == dtype and np.array_equal(back, img)


def test_wrong_row_count_refused():
    w = PngStreamWriter(io.BytesIO(), 4, 4, 1)
    w.write(np.zeros((2, 4), np.uint8))
    with pytest.raises(ValueError):
        w.close()
    with pytest.raises(ValueError):
        w.write(np.zeros((3, 4), np.uint8))
