"""The ChArUco board: its definition, its printable image, its corners in 3-D and their detection in an image.

Board frame (OpenCV's): origin at the outer corner of the first square, x along
the ``squares_x`` squares, y along the ``squares_y`` squares (downwards in the
generated image), z = x cross y, pointing *into* the board: a camera that
sees the printed face is on the board's negative-z side.

The chessboard corners (the inner corners where two black squares touch) are
the calibration points; corner ``i`` is ``corner_points()[i]``, numbered
along x first.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Self

import cv2
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Dictionaries a board may use (OpenCV's predefined ArUco dictionaries).
DICTIONARIES: tuple[str, ...] = tuple(sorted(name for name in dir(cv2.aruco) if name.startswith("DICT_")))


class BoardSettings(BaseModel):
    """A ChArUco board: ``squares_x`` by ``squares_y`` squares of ``square_m``, ArUco markers of ``marker_m``.

    The defaults are a 7 x 5 board of 40 mm squares with 30 mm 5x5 markers
    (28 x 20 cm: A3, or A4 scaled to fit); measure the printed squares and
    give the measured size, the calibration's scale comes from it (the
    hand-eye translation; the intrinsics do not depend on it). ``legacy_pattern``
    reads boards made by OpenCV before 4.6 or by generators that follow that
    convention (calib.io) when the number of rows is even.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    squares_x: int = Field(default=7, ge=3, le=40, description="Squares along the board's x axis.")
    squares_y: int = Field(default=5, ge=3, le=40, description="Squares along the board's y axis.")
    square_m: float = Field(default=0.04, gt=0.0, le=1.0, description="Side of a chessboard square, metres.")
    marker_m: float = Field(default=0.03, gt=0.0, le=1.0, description="Side of an ArUco marker, metres.")
    dictionary: str = Field(default="DICT_5X5_100", description="OpenCV predefined ArUco dictionary.")
    legacy_pattern: bool = False

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if self.marker_m >= self.square_m:
            raise ValueError(f"marker_m {self.marker_m} must be smaller than square_m {self.square_m}")
        if self.dictionary not in DICTIONARIES:
            raise ValueError(f"dictionary {self.dictionary!r} is not one of OpenCV's: {', '.join(DICTIONARIES)}")
        markers = (self.squares_x * self.squares_y) // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        if markers > size:
            raise ValueError(
                f"a {self.squares_x} x {self.squares_y} board has {markers} markers; {self.dictionary} has only {size}"
            )
        return self

    @property
    def size_m(self) -> tuple[float, float]:
        """Width (x) and height (y) of the board's squares, metres."""
        return self.squares_x * self.square_m, self.squares_y * self.square_m

    @property
    def centre_m(self) -> NDArray[np.float64]:
        """Centre of the board in the board frame, (3,)."""
        width, height = self.size_m
        return np.array([width / 2.0, height / 2.0, 0.0])

    def board(self) -> Board:
        return Board(self)


@dataclass(frozen=True)
class Detection:
    """The board corners found in one image: ids (N,), pixels (N, 2) and the matching board points (N, 3)."""

    ids: NDArray[np.int32]
    pixels: NDArray[np.float64]
    points: NDArray[np.float64]
    markers: int

    @property
    def count(self) -> int:
        return int(self.ids.shape[0])


class Board:
    """An OpenCV ``CharucoBoard`` built from :class:`BoardSettings`, with its detector and image."""

    def __init__(self, settings: BoardSettings) -> None:
        self.settings = settings
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, settings.dictionary))
        self.cv_board = cv2.aruco.CharucoBoard(
            (settings.squares_x, settings.squares_y), settings.square_m, settings.marker_m, dictionary
        )
        self.cv_board.setLegacyPattern(settings.legacy_pattern)

    @cached_property
    def detector(self) -> cv2.aruco.CharucoDetector:
        charuco = cv2.aruco.CharucoParameters()
        charuco.tryRefineMarkers = True
        markers = cv2.aruco.DetectorParameters()
        # Sub-pixel marker corners: the ChArUco corners are refined on the image anyway, but the better the
        # markers the better the local homography that seeds that refinement.
        markers.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        return cv2.aruco.CharucoDetector(self.cv_board, charuco, markers)

    def corner_points(self) -> NDArray[np.float64]:
        """The chessboard corners in the board frame (metres), (N, 3), N = (squares_x - 1)(squares_y - 1)."""
        return np.asarray(self.cv_board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    @property
    def corner_count(self) -> int:
        return (self.settings.squares_x - 1) * (self.settings.squares_y - 1)

    def image(self, pixels_per_square: int = 100, margin_px: int | None = None) -> NDArray[np.uint8]:
        """The board as a grey image (white margin ``margin_px``, default half a square), for printing or rendering.

        The image is exactly ``squares * pixels_per_square + 2 margin`` wide and
        high, so board point (x, y) is at pixel ``margin - 0.5 + (x, y) /
        square_m * pixels_per_square`` (pixel centres at integers).
        """
        margin = pixels_per_square // 2 if margin_px is None else margin_px
        size = (
            self.settings.squares_x * pixels_per_square + 2 * margin,
            self.settings.squares_y * pixels_per_square + 2 * margin,
        )
        return self.cv_board.generateImage(size, marginSize=margin, borderBits=1)

    def detect(self, image: NDArray[np.uint8]) -> Detection:
        """The board corners visible in ``image`` (grey or BGR); an empty :class:`Detection` when none."""
        grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        corners, ids, _marker_corners, marker_ids = self.detector.detectBoard(grey)
        markers = 0 if marker_ids is None else len(marker_ids)
        if ids is None or len(ids) == 0:
            return Detection(np.zeros(0, np.int32), np.zeros((0, 2)), np.zeros((0, 3)), markers)
        ids = np.asarray(ids, dtype=np.int32).reshape(-1)
        pixels = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        return Detection(ids, pixels, self.corner_points()[ids], markers)

    def usable(self, detection: Detection, min_corners: int = 6) -> bool:
        """Enough corners, and not all on one line (a pose needs them spread over the plane)."""
        if detection.count < min_corners:
            return False
        ids = detection.ids.reshape(-1, 1).astype(np.int32)
        return not bool(self.cv_board.checkCharucoCornersCollinear(ids))
