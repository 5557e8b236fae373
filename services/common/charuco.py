"""The ChArUco calibration board `pf calibrate` looks for, and the simulator renders on its tool.

``BOARD`` squares of ``SQUARE_M`` with ArUco markers (4x4 dictionary, ids from 0) of ``MARKER_M``,
inside a white margin of ``MARGIN_M``. To print it: `board_image()` at ``TEXTURE_PX_PER_M`` pixels
per metre (check the printed square with a ruler).
"""

from __future__ import annotations

import cv2
import numpy as np

BOARD = (7, 5)          # squares across, down
SQUARE_M = 0.02
MARKER_M = 0.015
MARGIN_M = 0.01
DICTIONARY = cv2.aruco.DICT_4X4_50
#: image pixels per metre of the board texture (0.2 mm per pixel)
TEXTURE_PX_PER_M = 5000


def board() -> cv2.aruco.CharucoBoard:
    return cv2.aruco.CharucoBoard(BOARD, SQUARE_M, MARKER_M, cv2.aruco.getPredefinedDictionary(DICTIONARY))


def board_size_m() -> tuple[float, float]:
    """Width and height of the printed board, margin included (m)."""
    return BOARD[0] * SQUARE_M + 2 * MARGIN_M, BOARD[1] * SQUARE_M + 2 * MARGIN_M


def board_image() -> np.ndarray:
    """The board as a grey image at ``TEXTURE_PX_PER_M`` (to print, or as the simulator's texture)."""
    w, h = board_size_m()
    size = (round(w * TEXTURE_PX_PER_M), round(h * TEXTURE_PX_PER_M))
    return board().generateImage(size, marginSize=round(MARGIN_M * TEXTURE_PX_PER_M), borderBits=1)
