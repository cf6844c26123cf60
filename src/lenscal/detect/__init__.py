"""Chessboard corner detection: :func:`detect_corners` (one image), :func:`detect_images` (many,
in worker processes), :func:`refine_corners` (sub-pixel refinement by point symmetry);
:func:`detect_charuco` (ChArUco boards, one image; ``detect_images(charuco=...)`` for many).

Modules: :mod:`.saddles` (candidates), :mod:`.lattice` (growing the grid), :mod:`.grid` (our grid
detector), :mod:`.subpixel` (refinement and checks), :mod:`.corners` (one image: detectors in
turn, order, checks), :mod:`.charuco` (ChArUco boards), :mod:`.batch` (many images). How it
works: ``docs/detection.md``.

Pixel convention: (0, 0) is the centre of the top-left pixel (OpenCV's corner convention).
Grey levels: uint8 as is, uint16 / 257, float images in [0, 1] x 255 (else as is).
"""
from ..images import IMAGE_EXTENSIONS, image_files, read_image, view_names
from .batch import detect_images
from .charuco import detect_charuco
from .corners import DETECTORS, DetectionResult, detect_corners, draw_corners
from .subpixel import refine_corners

__all__ = ["detect_corners", "detect_charuco", "detect_images", "refine_corners", "DetectionResult", "draw_corners",
           "DETECTORS", "read_image", "image_files", "view_names", "IMAGE_EXTENSIONS"]
