"""Matching an image pair down the pyramid after Mayer (2008), with the relative orientation on every level.

:func:`prepare_image` builds the pyramid of an image and runs the Förstner operator on every level
(:class:`ImageFeatures`, computed once per image and shared by all the pairs it is in; the
correlation patches of each level are cached in it on first use).
:func:`match_pair` then matches two prepared images:

1. **Start level.** The coarsest pyramid level on which both images have at least
   ``PairOptions.start_min_points`` Förstner points (Mayer extracts points "at a resolution of about
   100 x 100 pixels"; the top level of our pyramids often has too few points for a reliable
   orientation, so we start lower when it does). If no level has that many, the level with the
   most points (the smaller count of the two images) is used. On it, every point of image 1 is
   correlated with every point of image 2 (``frames``: patches normalized by the point's
   orientation, the eigenvector of the structure tensor, and patches in the image axes, the better
   of the two; :mod:`matching.correlation`); mutual best matches with a correlation coefficient
   (CCC) of at least ``min_ccc`` = 0.5 are candidates. Each candidate is checked by affine
   least-squares matching (LSM, ``start_lsm``: CCC >= 0.8, estimated accuracy ``sigma`` <= 0.3 px
   of that level, up to 40 iterations; :class:`matching.lsm.LsmOptions`), and the relative
   orientation is estimated robustly on the LSM positions with
   :func:`sfm.geometry.two_view.estimate_two_view` (five-point RANSAC, GRIC; at least
   ``start_min_matches`` inliers), the cameras scaled to the level (``camera.scaled(0.5**l)``,
   which follows the same pixel-centre convention as :func:`matching.pyramid.level_to_level`).
   These few matches (the mutual best over the whole image, under a wide baseline often a few
   dozen) only seed the orientation: with ``rematch_start`` the start level is matched a second
   time, guided by it as in 2. with the strict ``lsm``, and oriented again with at least
   ``min_matches`` inliers. If that fails, the next finer level is tried (``start_attempts``
   levels in all), and finally the seed matches of all the attempted levels together, on the
   finest of them (each level contributes other points).
   A pair whose orientation is known from elsewhere (:class:`PairSeed`: matches and a relative
   pose, e.g. of the pair matched the other way round) skips the all-against-all correlation: its
   start level (``seed_level``) is matched guided by the seed, as the start level matched again.
2. **Down the pyramid.** On each finer level down to ``finest_level``, a point ``j`` of image 2
   is a candidate for point ``i`` of image 1 only within the *epipolar band* of ``i`` under the
   essential matrix of the previous level (half width ``band_px`` pixels of this level, widened to
   ``band_sigmas`` times the previous level's RMS Sampson error carried to this level), and within
   the *disparity window* predicted from the inlier matches of the previous level: each of the
   ``window_neighbors`` nearest coarser matches predicts the point's position (``window_model``;
   by default the point of its epipolar line at the neighbour's depth under the previous level's
   relative pose), the window is centred on the median prediction, with a radius of ``window_px``
   pixels of this level plus ``window_spread`` times the spread of the predictions (per point, or
   the 90th percentile over the points with ``window_per_point=False``). All of this is done on
   undistorted pixel coordinates of the level, where the epipolar lines are straight. The mutual
   best candidates (CCC >= ``min_ccc``) go through LSM, started with the affine part of the
   nearest coarser match. Where that gives fewer than ``search_below`` matches
   (``search_below_finest`` on ``finest_level``; wide baselines,
   where few corners repeat under the foreshortening), the points of image 1 left without a match
   are also searched for along their epipolar lines: an axis-aligned patch of image 1 against
   patches of image 2 sampled every ``search_step`` pixel of the line inside the window, through
   the affine map of the nearest coarser match (:func:`matching.correlation.match_positions`), the
   best position (CCC >= ``search_min_ccc``) through LSM; on ``finest_level`` the inliers of the
   previous level are then also carried to it and refined by LSM (they keep their Förstner points
   and level, ``PairMatches.level``). Two matches whose image-2 positions are
   closer than ``unique_px`` are one point matched twice: the one of the larger LSM CCC is kept.
   The orientation is then estimated again on the level's LSM matches; each level's orientation is
   more precise than the last (Mayer: images over 1 Mpixel are oriented again on a finer level).
   The levels above ``finest_level`` only guide the next one, so there only the strongest
   ``guide_max_points`` points of each image are matched. A level that yields fewer than
   ``min_matches`` inliers or no orientation ends the descent; the previous level is then the last
   matched level.
3. **Level 0.** By default level 0 itself is matched as in 2. (its Förstner points are there
   anyway), with a larger LSM template than on the coarser levels (``lsm_level0``: 25 x 25 pixels,
   ``lsm_level0_large``: 31 x 31 pixels for images over 1 Mpixel; the precision of a match grows
   with its template, and the full-resolution corners are small: on the 26 Strecha pairs 31 x 31
   gives epipolar residuals up to 19 % (median 8 %) smaller than 25 x 25 and 3 % more matches, at
   about 25 % more level-0 LSM time; on smaller images it does worse).
   With ``finest_level > 0`` the inlier matches of the last matched level are instead carried to
   the next finer level and tracked down by LSM on every level
   (:func:`matching.tracking.track_to_level0`, the template centred on the carried point of
   image 1), with ``lsm_level0`` on level 0. Either way the final orientation is estimated on the
   level-0 matches with the original cameras, and its inliers are the matches returned.

   LSM's iterations dominate the run time; the defaults stop at a step of 0.01 px (0.02 px with
   over-relaxed steps on the level 0 of large images; the accuracy of good matches is 0.03 to
   0.05 px, the remaining iteration error there 0.03 of a match's standard deviation, median)
   after at most 15 (coarser levels) or 20 (level 0) iterations. Matches that need more are not worth them: on the Middlebury rings those
   converging after 20 to 60 iterations lie 0.2 to 0.8 px from the reference epipolar lines, those
   converging within 20 about 0.07 to 0.2 px.

A pair that cannot be matched or oriented (no points, too few matches, no essential matrix) gives
a :class:`PairMatches` with zero matches and the reason in ``report["reason"]`` (also logged on
the ``"sfm"`` logger); only invalid arguments raise :class:`ValueError`.

Lengths are in pixels of the level concerned unless said otherwise; returned positions and
covariances are in level-0 pixels (centre of the top-left pixel at (0, 0), :mod:`sfm.conventions`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass, field
from numbers import Integral

import numpy as np
from scipy.spatial import cKDTree

from matching.correlation import (extract_patches, initial_affine, local_affine, match_all, match_guided,
                                  match_positions, normalize_patches)
from matching.foerstner import FoerstnerOptions, Points, detect_pyramid
from matching.image_io import Image
from matching.lsm import LsmOptions, LsmResult, least_squares_match
from matching.pyramid import DEFAULT_SIGMA, DEFAULT_TOP_SIZE, Pyramid, build_pyramid, level_to_level
from matching.tracking import TrackOptions, to_finer_level, track_to_level0
from sfm.geometry.camera import Camera
from sfm.geometry.essential import essential_from_pose, homogeneous, sampson_error
from sfm.geometry.rigid import Rigid3
from sfm.geometry.two_view import TwoViewOptions, TwoViewResult, estimate_two_view
from sfm.validation import in_range, positive

log = logging.getLogger("sfm")

#: Quantile of the per-point spread of the neighbours' displacements that sets a level's window radius.
WINDOW_SPREAD_QUANTILE = 0.9
#: Patch frames of the correlation (:attr:`PairOptions.frames`).
FRAMES = ("oriented", "axis", "both")
#: How a coarser match predicts a point's position (:attr:`PairOptions.window_model`).
WINDOW_MODELS = ("depth", "affine", "displacement")


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise ValueError(f"{name}: must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_type(name: str, value, kind: type) -> None:
    if not isinstance(value, kind):
        raise ValueError(f"{name}: expected {kind.__name__}, got {type(value).__name__}")


# --------------------------------------------------------------------------- features of one image


@dataclass(frozen=True)
class FeatureOptions:
    """Options of :func:`prepare_image`.

    Attributes
    ----------
    top_size : geometric-mean side of the top pyramid level, pixels (:func:`matching.pyramid.build_pyramid`)
    pyramid_sigma : anti-aliasing filter of each halving, pixels of the finer level (>= 0.5)
    foerstner : options of the Förstner operator, used on every level
    noise_sigma : standard deviation of the level-0 image noise, grey values; ``None`` estimates it
    """

    top_size: float = DEFAULT_TOP_SIZE
    pyramid_sigma: float = DEFAULT_SIGMA
    foerstner: FoerstnerOptions = field(default_factory=FoerstnerOptions)
    noise_sigma: float | None = None

    def __post_init__(self) -> None:
        positive("top_size", self.top_size)
        in_range("pyramid_sigma", self.pyramid_sigma, 0.5, np.inf)
        _check_type("foerstner", self.foerstner, FoerstnerOptions)
        if self.noise_sigma is not None:
            in_range("noise_sigma", self.noise_sigma, 0.0, np.inf)


@dataclass(frozen=True, eq=False)
class ImageFeatures:
    """The pyramid of one image with the Förstner points of every level.

    Attributes
    ----------
    pyramid : the image pyramid, level 0 = the original grey image
    points : one :class:`matching.foerstner.Points` per level, coordinates of that level
    seconds : wall time of :func:`prepare_image` (pyramid and points)
    """

    pyramid: Pyramid
    points: tuple[Points, ...]
    seconds: float = 0.0
    _descriptors: dict = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        _check_type("pyramid", self.pyramid, Pyramid)
        if len(self.points) != len(self.pyramid):
            raise ValueError(f"points: expected one Points per pyramid level ({len(self.pyramid)}), "
                             f"got {len(self.points)}")
        for level, pts in enumerate(self.points):
            _check_type(f"points[{level}]", pts, Points)
            if pts.level != level:
                raise ValueError(f"points[{level}]: holds the points of level {pts.level}")

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)`` of level 0."""
        return self.pyramid[0].shape

    def descriptors(self, level: int, size: int, frame: str = "oriented") -> tuple[np.ndarray, np.ndarray]:
        """Zero-mean unit-norm patches of the points of ``level`` (cached).

        Parameters
        ----------
        level : pyramid level
        size : odd patch side, pixels of the level
        frame : ``"oriented"`` (rotation-normalized: in the frame of each point's orientation) or
            ``"axis"`` (in the image axes)

        Returns
        -------
        descriptors : (N, size * size), zero rows where not valid
        valid : (N,) the patch lies inside the image and is not constant
        """
        key = (_check_int("level", level, 0), _check_int("size", size, 3), frame)
        if frame not in FRAMES[:2]:
            raise ValueError(f"frame: must be 'oriented' or 'axis', got {frame!r}")
        if level >= len(self.pyramid):
            raise ValueError(f"level: the pyramid has levels 0..{len(self.pyramid) - 1}, got {level}")
        if key not in self._descriptors:
            pts = self.points[level]
            theta = pts.orientation if frame == "oriented" else None
            patches, valid = extract_patches(self.pyramid[level], pts.xy, theta, size)
            self._descriptors[key] = normalize_patches(patches, valid)
        return self._descriptors[key]


def prepare_image(image_or_gray: Image | np.ndarray, options: FeatureOptions | None = None) -> ImageFeatures:
    """Pyramid and Förstner points of every level of one image.

    Parameters
    ----------
    image_or_gray : a :class:`matching.image_io.Image` (its ``gray`` is used) or an (H, W) grey
        image with values in [0, 1]
    options : :class:`FeatureOptions`

    Returns
    -------
    :class:`ImageFeatures` (the correlation patches are computed on first use by :func:`match_pair`)
    """
    opt = FeatureOptions() if options is None else options
    _check_type("options", opt, FeatureOptions)
    gray = image_or_gray.gray if isinstance(image_or_gray, Image) else image_or_gray
    t0 = time.perf_counter()
    pyramid = build_pyramid(gray, top_size=opt.top_size, sigma=opt.pyramid_sigma)
    points = detect_pyramid(pyramid, opt.foerstner, noise_sigma=opt.noise_sigma)
    seconds = time.perf_counter() - t0
    log.debug("prepare_image: %s, %s points per level, %.2f s", pyramid.shapes[0], [len(p) for p in points], seconds)
    return ImageFeatures(pyramid, tuple(points), seconds)


# --------------------------------------------------------------------------- pair options and result


@dataclass(frozen=True)
class PairOptions:
    """Options of :func:`match_pair` (lengths in pixels of the level they are used on).

    Attributes
    ----------
    start_min_points : points per image the start level needs at least (the coarsest such level is used)
    finest_level : the finest level matched by correlation; the matches of the last matched level are
        tracked to level 0 by LSM when it is above 0 (0: match on level 0 itself)
    start_attempts : levels tried as the start, from the start level down (a start level whose
        orientation fails hands over to the next finer one)
    patch_size : odd side of the correlation patches, pixels
    frames : patch frames of the correlation: ``"oriented"`` (rotation-normalized by each point's
        orientation, Mayer), ``"axis"`` (image axes) or ``"both"`` (the larger CCC of the two; the
        axis-aligned frame wins where the images are hardly rotated against each other and the
        orientations change under foreshortening, the oriented one under rotation)
    min_ccc : smallest correlation coefficient of a candidate (Mayer: 0.5, loose; LSM checks again)
    half_turn : also correlate with patch 2 turned by 180 degrees (orientations are modulo pi)
    band_px : smallest half width of the epipolar band, pixels
    band_sigmas : the band is at least this many times the previous level's RMS Sampson error
        carried to this level (doubled per level)
    window_neighbors : coarser matches that predict the displacement of a point (0: no window)
    window_px : smallest radius of the disparity window, pixels
    window_spread : the radius adds this many times the spread of the neighbours' predictions
        (largest distance from their median), carried to this level: of each point with
        ``window_per_point``, else the 90th percentile over the points (one radius per level)
    window_model : how a neighbour predicts a point's position: ``"depth"`` (the point of its
        epipolar line at the neighbour's inverse depth under the previous level's relative pose:
        the rotation's share of the motion, the same at every depth, is exact, only the depth is
        borrowed), ``"affine"`` (the neighbour's LSM affine map, ``x2 + A (x - x1)``) or
        ``"displacement"`` (the neighbour's ``x2 - x1``)
    window_per_point : a disparity window per point (see ``window_spread``), else one per level
    guide_max_points : on the guided levels above ``finest_level`` only the strongest this many
        points of each image are matched (``None``: all); those levels serve the orientation and the
        displacement prior of the next level, for which a thousand matches are plenty
    min_matches : a level with fewer inliers than this ends the descent (and fails the pair on the
        start level)
    start_lsm : least-squares matching of the start level's all-against-all candidates; its matches
        only serve the first orientation (with ``rematch_start``), so its thresholds may be looser
        and its iterations more than ``lsm``'s (the candidates are few)
    start_min_matches : inliers the first orientation needs at least (with ``rematch_start``; the
        re-matched start level needs ``min_matches``)
    rematch_start : match the start level a second time, guided by its first orientation (as a
        guided level, with ``lsm``): the epipolar band admits partners that are not the mutual best
        over the whole image
    seed_level : the level a pair with a :class:`PairSeed` starts on (guided by the seed, as the
        start level matched again); None: the start level of the pair (:func:`_start_level`), so
        that it goes down the pyramid like any pair. Clipped to the pyramids' common levels and
        ``finest_level``
    search_below : a guided level above ``finest_level`` (or the start level matched again) whose
        point-to-point candidates give fewer LSM matches than this also searches along the epipolar
        lines: every unmatched point of image 1 is correlated with image 2 at every ``search_step``
        pixels of its epipolar line inside its disparity window (an axis-aligned patch against one
        sampled through the affine map of the nearest coarser match,
        :func:`matching.correlation.match_positions`), and the best position goes through LSM
        (0: never; needs ``window_neighbors`` > 0); those levels only guide the next one, a hundred
        matches do that
    search_below_finest : the same for ``finest_level``, whose matches are the result; there the
        previous level's inliers are also carried to it by LSM
    search_step : spacing of the positions searched along an epipolar line, pixels
    search_max_positions : positions one level's line search correlates at most (about a
        microsecond each on level 0). Beyond it the longest chords are shortened, all to the same
        half length, until the total fits: their windows are the widest because the coarser
        matches around them disagree, which is where a search of the whole line finds the least
        (a false orientation of a pair with repeated structure asked for 17.6 million on level 0,
        25 s; correct pairs on the reference sets ask for 0.03 to 1.6 million)
    search_min_ccc : smallest CCC of the best position of a search (higher than ``min_ccc``: the
        search sees every position of a line, not only points, and positions of a CCC below 0.7
        rarely pass LSM)
    unique_px : two matches of one level whose image-2 positions are closer than this are one
        point matched twice: only the one with the larger LSM CCC is kept
    lsm : least-squares matching on the levels above 0 (thresholds in pixels of that level)
    lsm_level0 : least-squares matching on level 0, by matching or tracking (a larger template than
        on the coarser levels: the finest level's corners are small, and their precision grows
        with the template)
    lsm_level0_large : the same for images of more than ``large_image_pixels`` pixels (Mayer's
        limit for a finer orientation): a larger template still, a step tolerance of 0.02 px and
        over-relaxed steps (:class:`matching.lsm.LsmOptions`; 15 % less work). On the Strecha images
        (6 Mpixel) 31 x 31 gives up to 19 % (median 8 %) smaller epipolar residuals than 25 x 25;
        on KITTI (0.45 Mpixel) 9 % larger ones and on the Middlebury dino two more failed pairs.
    large_image_pixels : see ``lsm_level0_large``
    two_view : robust relative orientation on every level (``max_error_px`` in pixels of that level)
    """

    start_min_points: int = 150
    finest_level: int = 0
    start_attempts: int = 2
    patch_size: int = 15
    frames: str = "oriented"
    min_ccc: float = 0.5
    half_turn: bool = True
    band_px: float = 2.0
    band_sigmas: float = 3.0
    window_neighbors: int = 8
    window_px: float = 6.0
    window_spread: float = 2.0
    window_model: str = "depth"
    window_per_point: bool = True
    guide_max_points: int | None = 1000
    min_matches: int = 20
    start_lsm: LsmOptions = field(
        default_factory=lambda: LsmOptions(tolerance=0.01, max_iterations=40, max_sigma=0.3))
    start_min_matches: int = 15
    rematch_start: bool = True
    seed_level: int | None = None
    search_below: int = 100
    search_below_finest: int = 200
    search_step: float = 1.0
    search_max_positions: int = 2_000_000
    search_min_ccc: float = 0.7
    unique_px: float = 1.0
    lsm: LsmOptions = field(default_factory=lambda: LsmOptions(tolerance=0.01, max_iterations=15))
    lsm_level0: LsmOptions = field(
        default_factory=lambda: LsmOptions(patch_size=25, tolerance=0.01, max_iterations=20))
    lsm_level0_large: LsmOptions = field(
        default_factory=lambda: LsmOptions(patch_size=31, tolerance=0.02, max_iterations=20, max_relaxation=1.5,
                                           max_coarse_relaxation=1.2))
    large_image_pixels: float = 1e6
    two_view: TwoViewOptions = field(default_factory=TwoViewOptions)

    def __post_init__(self) -> None:
        _check_int("start_min_points", self.start_min_points, 5)
        _check_int("finest_level", self.finest_level, 0)
        _check_int("start_attempts", self.start_attempts, 1)
        if _check_int("patch_size", self.patch_size, 3) % 2 == 0:
            raise ValueError(f"patch_size: must be odd, got {self.patch_size!r}")
        if self.frames not in FRAMES:
            raise ValueError(f"frames: must be one of {FRAMES}, got {self.frames!r}")
        in_range("min_ccc", self.min_ccc, -1.0, 1.0)
        if not isinstance(self.half_turn, bool):
            raise ValueError(f"half_turn: expected a bool, got {self.half_turn!r}")
        positive("band_px", self.band_px)
        in_range("band_sigmas", self.band_sigmas, 0.0, np.inf)
        _check_int("window_neighbors", self.window_neighbors, 0)
        positive("window_px", self.window_px)
        in_range("window_spread", self.window_spread, 0.0, np.inf)
        if self.window_model not in WINDOW_MODELS:
            raise ValueError(f"window_model: must be one of {WINDOW_MODELS}, got {self.window_model!r}")
        if not isinstance(self.window_per_point, bool):
            raise ValueError(f"window_per_point: expected a bool, got {self.window_per_point!r}")
        if self.guide_max_points is not None:
            _check_int("guide_max_points", self.guide_max_points, 5)
        _check_int("min_matches", self.min_matches, 5)
        _check_type("start_lsm", self.start_lsm, LsmOptions)
        _check_int("start_min_matches", self.start_min_matches, 5)
        if not isinstance(self.rematch_start, bool):
            raise ValueError(f"rematch_start: expected a bool, got {self.rematch_start!r}")
        if self.seed_level is not None:
            _check_int("seed_level", self.seed_level, 0)
        _check_int("search_below", self.search_below, 0)
        _check_int("search_below_finest", self.search_below_finest, 0)
        positive("search_step", self.search_step)
        _check_int("search_max_positions", self.search_max_positions, 1)
        in_range("search_min_ccc", self.search_min_ccc, -1.0, 1.0)
        in_range("unique_px", self.unique_px, 0.0, np.inf)
        _check_type("lsm", self.lsm, LsmOptions)
        _check_type("lsm_level0", self.lsm_level0, LsmOptions)
        _check_type("lsm_level0_large", self.lsm_level0_large, LsmOptions)
        positive("large_image_pixels", self.large_image_pixels)
        _check_type("two_view", self.two_view, TwoViewOptions)


@dataclass(frozen=True, eq=False)
class PairSeed:
    """A start of :func:`match_pair` known from elsewhere: matches of the pair and a relative pose
    that they fit, e.g. the pair matched the other way round (image 2 as image 1).

    With a seed the all-against-all correlation of the start level is skipped: the seed level
    (``PairOptions.seed_level``) is matched guided by the seed, as the start level matched again
    (the epipolar band of the seed's essential matrix, the disparity window predicted by the seed
    matches), and oriented; the pair then goes down the pyramid as usual. A seed that does not
    fit the images fails the pair like a start level without orientation.

    Attributes
    ----------
    x1 : (M, 2) level-0 pixels in image 1, M >= 5
    x2 : (M, 2) level-0 pixels in image 2
    cam2_from_cam1 : the relative pose of the two cameras (only the direction of its translation
        counts; it must not be zero)
    """

    x1: np.ndarray
    x2: np.ndarray
    cam2_from_cam1: Rigid3

    def __post_init__(self) -> None:
        x1, x2 = np.array(self.x1, np.float64), np.array(self.x2, np.float64)
        for name, x in (("x1", x1), ("x2", x2)):
            if x.ndim != 2 or x.shape[1] != 2 or not np.isfinite(x).all():
                raise ValueError(f"{name}: expected finite (M, 2) pixels, got shape {x.shape}")
        if len(x1) != len(x2) or len(x1) < 5:
            raise ValueError(f"x1, x2: expected the same number M >= 5 of matches, got {len(x1)} and {len(x2)}")
        _check_type("cam2_from_cam1", self.cam2_from_cam1, Rigid3)
        if not np.linalg.norm(self.cam2_from_cam1.translation) > 0:
            raise ValueError("cam2_from_cam1: the translation must not be zero")
        object.__setattr__(self, "x1", x1)
        object.__setattr__(self, "x2", x2)

    def __len__(self) -> int:
        return len(self.x1)

    @staticmethod
    def reversed(matches: "PairMatches") -> "PairSeed":
        """The seed of the pair matched the other way round from its :class:`PairMatches` (oriented)."""
        if matches.two_view is None or matches.two_view.cam2_from_cam1 is None or len(matches) < 5:
            raise ValueError("matches: expected an oriented pair with at least 5 matches")
        return PairSeed(matches.x2, matches.x1, matches.two_view.cam2_from_cam1.inverse())


@dataclass(frozen=True, eq=False)
class PairMatches:
    """The accepted matches of a pair (N matches, the inliers of the final orientation).

    Attributes
    ----------
    x1 : (N, 2) level-0 pixels in image 1 (LSM template centres)
    x2 : (N, 2) level-0 pixels in image 2
    cov2 : (N, 2, 2) level-0 px^2, LSM covariance of ``x2`` relative to ``x1``
    ccc : (N,) LSM correlation coefficient on level 0
    sigma : (N,) level-0 pixels, ``sqrt(largest eigenvalue of cov2)``
    index1 : (N,) index of the match's Förstner point in ``features1.points[level]``
    index2 : (N,) index of the match's Förstner point in ``features2.points[level]``, -1 for a match
        found by the search along the epipolar line (image 2 has no Förstner point there)
    level : (N,) pyramid level of the match's Förstner points (``index1``, ``index2``): the level it
        was found on by correlation, or a coarser one whose match was carried to the finest level
    two_view : the final orientation, estimated on the ``report["final"]["candidates"]`` level-0
        matches of which ``x1, x2`` are the inliers (``two_view.inlier_mask`` selects them); None
        when the pair failed before it
    report : JSON-ready decisions, counts and timings per level; ``report["reason"]`` says why a
        pair has no matches (absent on success)
    """

    x1: np.ndarray
    x2: np.ndarray
    cov2: np.ndarray
    ccc: np.ndarray
    sigma: np.ndarray
    index1: np.ndarray
    index2: np.ndarray
    level: np.ndarray
    two_view: TwoViewResult | None
    report: dict

    def __len__(self) -> int:
        return len(self.x1)

    @property
    def success(self) -> bool:
        """The pair was oriented and has matches."""
        return len(self) > 0

    @staticmethod
    def failed(report: dict, reason: str, two_view: TwoViewResult | None = None) -> "PairMatches":
        """No matches, with ``reason`` recorded in ``report`` (and logged)."""
        log.info("match_pair: no matches: %s", reason)
        report["reason"] = reason
        idx = np.zeros(0, np.intp)
        return PairMatches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0), np.zeros(0),
                           idx, idx.copy(), idx.copy(), two_view, report)


# --------------------------------------------------------------------------- one level


@dataclass(frozen=True, eq=False)
class _LevelMatches:
    """LSM-checked matches of one level (M), positions in pixels of that level."""

    level: int
    i1: np.ndarray  # (M,) point indices on level ``src``
    i2: np.ndarray  # (M,) point indices on level ``src``, -1 for a match found by the search along the lines
    x1: np.ndarray  # (M, 2) image-1 template centres
    x2: np.ndarray  # (M, 2) LSM positions in image 2
    A: np.ndarray  # (M, 2, 2) LSM affine parts
    cov: np.ndarray  # (M, 2, 2)
    ccc: np.ndarray  # (M,)
    sigma: np.ndarray  # (M,)
    src: np.ndarray | None = None  # (M,) level of the Förstner points i1, i2 (None: all ``level``)

    NAMES = ("i1", "i2", "x1", "x2", "A", "cov", "ccc", "sigma", "src")

    def __post_init__(self) -> None:
        if self.src is None:
            object.__setattr__(self, "src", np.full(len(self.i1), self.level, dtype=np.intp))

    def __len__(self) -> int:
        return len(self.i1)

    def subset(self, mask: np.ndarray) -> "_LevelMatches":
        return _LevelMatches(self.level, *(getattr(self, f)[mask] for f in self.NAMES))

    @staticmethod
    def concatenate(level: int, parts: list["_LevelMatches"]) -> "_LevelMatches":
        return _LevelMatches(level, *(np.concatenate([getattr(p, f) for p in parts]) for f in _LevelMatches.NAMES))

    @staticmethod
    def from_lsm(level: int, i1: np.ndarray, i2: np.ndarray, x1: np.ndarray, res: LsmResult,
                 src: np.ndarray | None = None) -> "_LevelMatches":
        ok = res.success
        return _LevelMatches(level, i1[ok], i2[ok], x1[ok], res.x2[ok], res.A[ok], res.cov[ok], res.ccc[ok],
                             res.sigma[ok], None if src is None else src[ok])


def _level_lsm(options: PairOptions, level: int, features: ImageFeatures) -> LsmOptions:
    """The LSM options of ``level`` for templates in the image of ``features``."""
    if level > 0:
        return options.lsm
    h, w = features.shape
    return options.lsm_level0_large if h * w > options.large_image_pixels else options.lsm_level0


def _lsm_check(f1: ImageFeatures, f2: ImageFeatures, level: int, i1: np.ndarray, i2: np.ndarray, A0: np.ndarray,
               lsm: LsmOptions) -> _LevelMatches:
    """LSM of the correlation candidates ``(i1, i2)`` started at the Förstner points with ``A0 (M, 2, 2)``;
    returns the successful ones."""
    x1, x2 = f1.points[level].xy[i1], f2.points[level].xy[i2]
    return _LevelMatches.from_lsm(level, i1, i2, x1, least_squares_match(f1.pyramid[level], f2.pyramid[level], x1,
                                                                        x2, A0, lsm))


def _unique(matches: _LevelMatches, radius: float) -> _LevelMatches:
    """Of matches whose image-2 positions lie within ``radius`` of each other (one point of image 2
    matched twice) only the one with the largest LSM CCC (the first on ties)."""
    if len(matches) < 2 or radius <= 0:
        return matches
    pairs = cKDTree(matches.x2).query_pairs(radius, output_type="ndarray")
    if len(pairs) == 0:
        return matches
    keep = np.ones(len(matches), bool)
    order = np.argsort(-matches.ccc, kind="stable")
    rank = np.empty(len(order), np.intp)
    rank[order] = np.arange(len(order))
    worse = np.where(rank[pairs[:, 0]] > rank[pairs[:, 1]], pairs[:, 0], pairs[:, 1])
    keep[worse] = False
    return matches.subset(keep)


def _orient(x1: np.ndarray, x2: np.ndarray, camera1: Camera, camera2: Camera, options: PairOptions,
            rng: np.random.Generator, min_matches: int | None = None) -> TwoViewResult | None:
    """Robust relative orientation, or None when there are too few matches to try."""
    need = options.min_matches if min_matches is None else min_matches
    if len(x1) < max(5, need):
        return None
    two_view = options.two_view
    if need < two_view.min_inliers:
        two_view = dataclasses.replace(two_view, min_inliers=need)
    return estimate_two_view(x1, x2, camera1, camera2, two_view, rng)


def _fundamental(E: np.ndarray, camera1: Camera, camera2: Camera) -> np.ndarray:
    """``F = K2^-T E K1^-1`` for undistorted pixels of the two cameras."""
    return np.linalg.inv(camera2.K).T @ E @ np.linalg.inv(camera1.K)


def _inverse_depths(n1: np.ndarray, n2: np.ndarray, pose) -> np.ndarray:
    """Inverse depths ``rho`` (M,) of matches ``n1 -> n2`` (normalized image coordinates, M x 2) under
    ``pose`` (cam2_from_cam1, unit translation): image 2 sees ``R (n1, 1) + rho t``, ``rho`` by least
    squares along the epipolar line (0 where the translation does not move the point)."""
    a = homogeneous(n1) @ pose.rotation.T  # (M, 3)
    t = pose.translation
    d = t[None, :2] - n2 * t[2]  # d rho = n2 a_z - a_xy
    r = n2 * a[:, 2:] - a[:, :2]
    den = np.einsum("mk,mk->m", d, d)
    return np.where(den > 1e-18, np.einsum("mk,mk->m", d, r) / np.where(den > 1e-18, den, 1.0), 0.0)


def _neighbour_prior(u1: np.ndarray, coarse_u1: np.ndarray, coarse_u2: np.ndarray, coarse_A: np.ndarray, k: int,
                     model: str, pose=None, camera1: Camera | None = None,
                     camera2: Camera | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position in image 2 predicted for points ``u1 (N, 2)`` (undistorted pixels) by their ``k``
    nearest coarser matches ``coarse_u1 -> coarse_u2`` (M, 2): the median of the neighbours'
    predictions (N, 2), their spread (N,) (largest distance from the median) and the index of the
    nearest coarser match (N,). A neighbour predicts (``model``, see :class:`PairOptions`):

    - ``"displacement"``: ``u1 + coarse_u2 - coarse_u1``;
    - ``"affine"``: ``coarse_u2 + A (u1 - coarse_u1)`` with its LSM affine map ``coarse_A (M, 2, 2)``;
    - ``"depth"``: the point of ``u1``'s epipolar line at the neighbour's inverse depth under ``pose``
      (cam2_from_cam1 of the undistorted ``camera1``, ``camera2``; the rotation's share of the motion,
      which is the same at every depth, is then exact).
    """
    k = min(k, len(coarse_u1))
    _, nn = cKDTree(coarse_u1).query(u1, k=k)
    nn = nn.reshape(len(u1), k)
    offset = u1[:, None, :] - coarse_u1[nn]  # (N, k, 2)
    if model == "affine":
        pred = coarse_u2[nn] + np.einsum("nkij,nkj->nki", coarse_A[nn], offset)
    elif model == "depth":
        K1i = np.linalg.inv(camera1.K)
        K2 = camera2.K
        norm = lambda u, Ki: u @ Ki[:2, :2].T + Ki[:2, 2]  # noqa: E731  undistorted pixels -> normalized
        rho = _inverse_depths(norm(coarse_u1, K1i), norm(coarse_u2, np.linalg.inv(K2)), pose)
        a = homogeneous(norm(u1, K1i)) @ pose.rotation.T  # (N, 3)
        X = a[:, None, :] + rho[nn][:, :, None] * pose.translation  # (N, k, 3)
        z = np.where(X[..., 2:] > 1e-9, X[..., 2:], np.nan)
        pred = (X[..., :2] / z) @ K2[:2, :2].T + K2[:2, 2]
        bad = ~np.isfinite(pred).all(axis=2)
        pred = np.where(bad[..., None], coarse_u2[nn] + offset, pred)  # behind camera 2: the displacement
    else:
        pred = coarse_u2[nn] + offset
    median = np.median(pred, axis=1)
    spread = np.linalg.norm(pred - median[:, None], axis=2).max(axis=1)
    return median, spread, nn[:, 0]


def _descriptor_sets(f1: ImageFeatures, f2: ImageFeatures, level: int, options: PairOptions) -> dict:
    """The descriptors and validity masks of both images for :func:`match_all` / :func:`match_guided`
    in the frames of ``options.frames`` (keyword arguments besides ``valid1``, ``valid2``)."""
    size = options.patch_size
    if options.frames == "axis":
        d1, v1 = f1.descriptors(level, size, "axis")
        d2, v2 = f2.descriptors(level, size, "axis")
        return {"desc1": d1, "desc2": d2, "valid1": v1, "valid2": v2, "half_turn": False}
    d1, v1 = f1.descriptors(level, size)
    d2, v2 = f2.descriptors(level, size)
    out = {"desc1": d1, "desc2": d2, "valid1": v1, "valid2": v2, "half_turn": options.half_turn}
    if options.frames == "both":
        out.update(axis1=f1.descriptors(level, size, "axis")[0], axis2=f2.descriptors(level, size, "axis")[0])
    return out


def _start_affine(f1: ImageFeatures, f2: ImageFeatures, level: int, m, options: PairOptions) -> np.ndarray:
    """LSM start ``A`` (M, 2, 2) of correlation matches ``m`` from the frames their CCC came from."""
    if options.frames == "axis":
        return np.broadcast_to(np.eye(2), (len(m.i1), 2, 2)).copy()
    return initial_affine(f1.points[level].orientation[m.i1], f2.points[level].orientation[m.i2], m.flipped,
                          axis=m.axis)


def _chord_cap(half: np.ndarray, step: float, max_positions: int) -> float | None:
    """The half length (pixels, a multiple of ``step``) to which the chords ``half (N,)`` longer than
    it are shortened so that the positions every ``step`` pixels, ``2 floor(half / step) + 1`` per
    chord, number at most ``max_positions`` (the longest such cap; 0 when even that does not fit);
    None when they fit already."""
    steps = np.floor(half / step)
    if (2 * steps + 1).sum() <= max_positions:
        return None
    lo, hi = 0, int(steps.max())  # the count at cap m * step grows with m; it fits at lo (or nowhere), not at hi
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if (2 * np.minimum(steps, mid) + 1).sum() <= max_positions:
            lo = mid
        else:
            hi = mid
    return float(lo * step)


def _line_positions(predicted: np.ndarray, lines: np.ndarray, radius: np.ndarray,
                    step: float, max_positions: int | None = None) -> tuple[np.ndarray, np.ndarray, float | None]:
    """Positions every ``step`` pixels along the (normalized) lines ``lines[i]`` within ``radius[i]``
    of ``predicted[i]`` (centred on its foot on the line), at most ``max_positions`` of them (the
    longest chords shortened, :func:`_chord_cap`): owner (M,), positions (M, 2) and the half length
    the chords were capped to (None: not capped)."""
    n = lines[:, :2]
    dist = np.einsum("nk,nk->n", n, predicted) + lines[:, 2]
    foot = predicted - dist[:, None] * n
    direction = np.stack([-n[:, 1], n[:, 0]], axis=1)
    half = np.sqrt(np.maximum(radius**2 - dist**2, 0.0))  # half chord of the window on the line
    cap = _chord_cap(half, step, max_positions) if max_positions is not None and len(half) else None
    if cap is not None:
        half = np.minimum(half, cap)
    top = int(np.floor(half.max() / step)) if len(half) else 0
    t = np.arange(-top, top + 1) * step
    inside = np.abs(t)[None, :] <= half[:, None]
    owner = np.nonzero(inside)[0]
    pos = foot[owner] + t[np.nonzero(inside)[1], None] * direction[owner]
    return owner, pos, cap


def _search_level(f1: ImageFeatures, f2: ImageFeatures, level: int, candidates: np.ndarray,
                  predicted: np.ndarray, lines: np.ndarray, radius: np.ndarray, A: np.ndarray, c2: Camera,
                  options: PairOptions) -> tuple[_LevelMatches, dict]:
    """The search along the epipolar lines for the image-1 points ``candidates`` (indices on ``level``):
    positions on each point's line (undistorted pixels of camera ``c2``) within ``radius`` of its
    predicted position, correlation through the affine maps ``A`` (N, 2, 2, of all points), LSM."""
    p1 = f1.points[level]
    info: dict = {"searched": int(len(candidates))}
    if len(candidates) == 0:
        return _empty_level(level), info
    nl = lines[candidates] / np.linalg.norm(lines[candidates, :2], axis=1, keepdims=True)
    owner, pos, cap = _line_positions(predicted[candidates], nl, radius[candidates], options.search_step,
                                      options.search_max_positions)
    info["positions"] = int(len(owner))
    if cap is not None:
        info["chords_capped_px"] = round(cap, 1)
    if c2.has_distortion:  # the lines are straight in undistorted pixels: back to the image's pixels
        pos = c2.img_from_normalized(c2.undistorted().cam_from_img(pos))
    d1, v1 = f1.descriptors(level, options.patch_size, "axis")
    found = match_positions(d1[candidates], f2.pyramid[level], owner, pos, A[candidates], size=options.patch_size,
                            min_ccc=options.search_min_ccc, valid1=v1[candidates])
    sel = np.flatnonzero(found.found)
    info["correlated"] = int(len(sel))
    i1 = candidates[sel]
    res = least_squares_match(f1.pyramid[level], f2.pyramid[level], p1.xy[i1], found.xy2[sel], A[i1],
                              _level_lsm(options, level, f1))
    matches = _LevelMatches.from_lsm(level, i1, np.full(len(i1), -1, np.intp), p1.xy[i1], res)
    info["lsm_ok"] = len(matches)
    return matches, info


def _carry(f1: ImageFeatures, f2: ImageFeatures, prev: _LevelMatches, level: int,
           options: PairOptions) -> _LevelMatches:
    """The matches ``prev`` of a coarser level carried to ``level`` and refined there by LSM (the
    template centred on the carried image-1 point; they keep their points and levels)."""
    x1 = level_to_level(prev.x1, prev.level, level)
    res = least_squares_match(f1.pyramid[level], f2.pyramid[level], x1, level_to_level(prev.x2, prev.level, level),
                              prev.A, _level_lsm(options, level, f1))
    return _LevelMatches.from_lsm(level, prev.i1, prev.i2, x1, res, prev.src)


def _empty_level(level: int) -> _LevelMatches:
    z = np.zeros(0)
    idx = np.zeros(0, np.intp)
    return _LevelMatches(level, idx, idx.copy(), np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                         np.zeros((0, 2, 2)), z, z.copy())


def _guided_level(f1: ImageFeatures, f2: ImageFeatures, level: int, prev: _LevelMatches, prev_result: TwoViewResult,
                  cams1: list[Camera], cams2: list[Camera], options: PairOptions) -> tuple[_LevelMatches, dict]:
    """Guided correlation + LSM on ``level`` from the inlier matches ``prev`` of the next coarser level
    (or of the same level, when it is matched again)."""
    p1, p2 = f1.points[level], f2.points[level]
    info: dict = {"points": [len(p1), len(p2)]}
    c1, c2 = cams1[level], cams2[level]
    u1, u2 = c1.undistort_points(p1.xy), c2.undistort_points(p2.xy)
    ok1, ok2 = np.isfinite(u1).all(axis=1), np.isfinite(u2).all(axis=1)
    u1, u2 = np.where(ok1[:, None], u1, 0.0), np.where(ok2[:, None], u2, 0.0)
    sets = _descriptor_sets(f1, f2, level, options)
    v1, v2 = sets.pop("valid1") & ok1, sets.pop("valid2") & ok2
    if level > options.finest_level and options.guide_max_points is not None:  # points are strongest first
        v1 = v1 & (np.arange(len(v1)) < options.guide_max_points)
        v2 = v2 & (np.arange(len(v2)) < options.guide_max_points)

    steps = prev.level - level
    band = max(options.band_px, options.band_sigmas * prev_result.sampson_rms_px * 2.0**steps)
    lines = homogeneous(u1) @ _fundamental(prev_result.E, c1, c2).T
    info["band_px"] = round(band, 3)
    guide: dict = {"lines": lines, "band": band}
    # the coarser matches on this level's undistorted pixels
    cu1 = c1.undistort_points(level_to_level(prev.x1, prev.level, level))
    cu2 = c2.undistort_points(level_to_level(prev.x2, prev.level, level))
    good = np.isfinite(cu1).all(axis=1) & np.isfinite(cu2).all(axis=1)
    cu1, cu2 = cu1[good], cu2[good]
    coarse_A = prev.A[good]
    predicted, spread, nearest = _neighbour_prior(u1, cu1, cu2, coarse_A, max(options.window_neighbors, 1),
                                                  options.window_model, prev_result.essential_pose, c1, c2)
    if options.window_neighbors > 0:
        if options.window_per_point:
            radius = options.window_px + options.window_spread * spread
            if v1.any():
                info["window_px"] = [round(float(q), 3) for q in np.quantile(radius[v1], [0.5, WINDOW_SPREAD_QUANTILE])]
        else:
            radius = options.window_px
            if v1.any():
                radius += options.window_spread * float(np.quantile(spread[v1], WINDOW_SPREAD_QUANTILE))
            info["window_px"] = round(radius, 3)
        guide.update(predicted=predicted, radius=radius)
    t0 = time.perf_counter()
    m = match_guided(sets.pop("desc1"), sets.pop("desc2"), u2, valid1=v1, valid2=v2, min_ccc=options.min_ccc, **sets,
                     **guide)
    info["correlated"] = len(m.i1)
    info["seconds_correlation"] = round(time.perf_counter() - t0, 4)
    t0 = time.perf_counter()
    A_prior = coarse_A[nearest]  # (N, 2, 2) the affine part of each point's nearest coarser match
    matches = _lsm_check(f1, f2, level, m.i1, m.i2, A_prior[m.i1], _level_lsm(options, level, f1))
    info["lsm_ok"] = len(matches)
    info["seconds_lsm"] = round(time.perf_counter() - t0, 4)
    search_below = options.search_below_finest if level == options.finest_level else options.search_below
    if len(matches) < search_below and options.window_neighbors > 0:
        t0 = time.perf_counter()
        todo = v1.copy()
        todo[matches.i1] = False
        found, search = _search_level(f1, f2, level, np.flatnonzero(todo), predicted, lines,
                                      np.broadcast_to(guide["radius"], (len(u1),)), A_prior, c2, options)
        info["search"] = search
        info["seconds_search"] = round(time.perf_counter() - t0, 4)
        matches = _LevelMatches.concatenate(level, [matches, found])
        if level == options.finest_level and prev.level > level:
            t0 = time.perf_counter()
            carried = _carry(f1, f2, prev, level, options)
            info["carried"] = {"candidates": len(prev), "lsm_ok": len(carried),
                               "seconds": round(time.perf_counter() - t0, 4)}
            matches = _LevelMatches.concatenate(level, [matches, carried])
    unique = _unique(matches, options.unique_px)
    if len(unique) < len(matches):
        info["matched_twice"] = len(matches) - len(unique)
    return unique, info


def _start_level(f1: ImageFeatures, f2: ImageFeatures, options: PairOptions) -> int | None:
    """The coarsest common level >= ``finest_level`` where both images have ``start_min_points``,
    else the one with the most points; None when no level is at or above ``finest_level``."""
    levels = list(range(options.finest_level, min(len(f1.pyramid), len(f2.pyramid))))
    if not levels:
        return None
    counts = [min(len(f1.points[lv]), len(f2.points[lv])) for lv in levels]
    enough = [lv for lv, n in zip(levels, counts) if n >= options.start_min_points]
    return max(enough) if enough else levels[int(np.argmax(counts))]


def _start_matches(f1: ImageFeatures, f2: ImageFeatures, level: int,
                   options: PairOptions) -> tuple[_LevelMatches, dict]:
    """All-against-all correlation + LSM on the start level."""
    p1, p2 = f1.points[level], f2.points[level]
    info: dict = {"points": [len(p1), len(p2)]}
    sets = _descriptor_sets(f1, f2, level, options)
    t0 = time.perf_counter()
    m = match_all(min_ccc=options.min_ccc, **sets)
    info["correlated"] = len(m.i1)
    info["seconds_correlation"] = round(time.perf_counter() - t0, 4)
    t0 = time.perf_counter()
    A0 = _start_affine(f1, f2, level, m, options)
    lsm = options.start_lsm if options.rematch_start else _level_lsm(options, level, f1)
    matches = _unique(_lsm_check(f1, f2, level, m.i1, m.i2, A0, lsm), options.unique_px)
    info["lsm_ok"] = len(matches)
    info["seconds_lsm"] = round(time.perf_counter() - t0, 4)
    return matches, info


def _why_not_oriented(result: TwoViewResult | None, n_matches: int, min_matches: int) -> str:
    """Why a level's orientation is not used (``result`` from :func:`_orient` on ``n_matches``)."""
    if result is None:
        return f"{n_matches} LSM matches, fewer than {min_matches}"
    if not result.success:
        return result.message
    return f"{result.num_inliers} inliers, fewer than {min_matches}"


def _record_orientation(info: dict, result: TwoViewResult | None, t0: float) -> None:
    info["seconds_orientation"] = round(time.perf_counter() - t0, 4)
    if result is None:
        info["decision"] = "too few matches"
        return
    info.update(decision=result.decision, inliers=result.num_inliers, sampson_rms_px=round(result.sampson_rms_px, 4))


def _oriented(result: TwoViewResult | None, min_matches: int) -> bool:
    return result is not None and result.success and result.num_inliers >= min_matches


def _start_seed(f1: ImageFeatures, f2: ImageFeatures, level: int, cams1: list[Camera], cams2: list[Camera],
                options: PairOptions, rng: np.random.Generator, report: dict):
    """Match ``level`` all against all and orient it (cameras of that level); the level's record is
    appended to ``report["levels"]``.

    Returns
    -------
    matches : the LSM matches of the level (None without points)
    result : their orientation (None when there were too few to try)
    why : "" on success, else why the level gave no orientation
    """
    counts = [len(f1.points[level]), len(f2.points[level])]
    if min(counts) < 5:
        report["levels"].append({"level": level, "guided": False, "points": counts})
        return None, None, f"too few Förstner points on the start level {level}: {counts}"
    matches, info = _start_matches(f1, f2, level, options)
    info = {"level": level, "guided": False, **info}
    report["levels"].append(info)
    return (matches, *_seed_orientation(matches, cams1[level], cams2[level], options, rng, info,
                                        f"the start level {level}"))


def _seed_orientation(matches: _LevelMatches, camera1: Camera, camera2: Camera, options: PairOptions,
                      rng: np.random.Generator, info: dict, what: str):
    """The first orientation of the start matches ``matches``: (result, why), recorded in ``info``."""
    t0 = time.perf_counter()
    need = options.start_min_matches if options.rematch_start else options.min_matches
    result = _orient(matches.x1, matches.x2, camera1, camera2, options, rng, need)
    _record_orientation(info, result, t0)
    if not _oriented(result, need):
        why = _why_not_oriented(result, len(matches.x1), need)
        log.info("match_pair: no orientation on %s (%s)", what, why)
        return result, f"no orientation on {what}: {why}"
    return result, ""


def _start_again(f1: ImageFeatures, f2: ImageFeatures, seed: _LevelMatches, seed_result: TwoViewResult,
                 cams1: list[Camera], cams2: list[Camera], options: PairOptions, rng: np.random.Generator,
                 report: dict, what: str):
    """The start level matched again, guided by the orientation ``seed_result`` of its matches
    ``seed``, and oriented again; returns (matches, result, why) as :func:`_start_seed`."""
    level = seed.level
    t_level = time.perf_counter()
    again, info = _guided_level(f1, f2, level, seed.subset(seed_result.inlier_mask), seed_result, cams1, cams2,
                                options)
    info = {"level": level, "guided": True, "again": True, **info}
    report["levels"].append(info)
    t0 = time.perf_counter()
    result = _orient(again.x1, again.x2, cams1[level], cams2[level], options, rng)
    _record_orientation(info, result, t0)
    info["seconds"] = round(time.perf_counter() - t_level, 4)
    if not _oriented(result, options.min_matches):
        why = _why_not_oriented(result, len(again.x1), options.min_matches)
        log.info("match_pair: no orientation on %s matched again (%s)", what, why)
        return again, result, f"no orientation on {what} matched again: {why}"
    return again, result, ""


def _pooled(seeds: list[_LevelMatches], level: int) -> _LevelMatches:
    """The start matches of several levels on ``level`` (their points keep their levels, ``src``)."""
    parts = [_LevelMatches(level, m.i1, m.i2, level_to_level(m.x1, m.level, level),
                           level_to_level(m.x2, m.level, level), m.A, m.cov * 4.0 ** (m.level - level), m.ccc,
                           m.sigma * 2.0 ** (m.level - level), m.src)
             for m in seeds]
    return _LevelMatches.concatenate(level, parts)


def _start(f1: ImageFeatures, f2: ImageFeatures, start: int, cams1: list[Camera], cams2: list[Camera],
           options: PairOptions, rng: np.random.Generator, report: dict):
    """The start: each of ``start_attempts`` levels from ``start`` down (all against all, first
    orientation, matched again), then the start matches of all the attempted levels together on the
    finest of them (with ``rematch_start``). Returns (matches, result, why) of the start level,
    ``report["start_level"]`` set on success."""
    seeds, reasons, result = [], [], None
    for level in range(start, max(start - options.start_attempts, options.finest_level - 1), -1):
        seed, result, why = _start_seed(f1, f2, level, cams1, cams2, options, rng, report)
        if not why and options.rematch_start:
            matches, result, why = _start_again(f1, f2, seed, result, cams1, cams2, options, rng, report,
                                                f"the start level {level}")
        elif not why:
            matches = seed
        if not why:
            report["start_level"] = level
            return matches, result, ""
        reasons.append(why)
        if seed is not None and len(seed):
            seeds.append(seed)
    if len(seeds) >= 2 and options.rematch_start:
        level = seeds[-1].level
        pooled = _pooled(seeds, level)
        info = {"level": level, "guided": False, "pooled": [m.level for m in seeds], "lsm_ok": len(pooled)}
        report["levels"].append(info)
        what = f"the start levels {[m.level for m in seeds]} together"
        result, why = _seed_orientation(pooled, cams1[level], cams2[level], options, rng, info, what)
        if not why:
            matches, result, why = _start_again(f1, f2, pooled, result, cams1, cams2, options, rng, report, what)
            if not why:
                report["start_level"] = level
                return matches, result, ""
        reasons.append(why)
    return None, result, "; ".join(reasons)


def _local_affines(x1: np.ndarray, x2: np.ndarray, k: int = 8) -> np.ndarray:
    """(M, 2, 2) affine parts of the map ``x1 -> x2`` of matches ``(M, 2)``, each fitted by least
    squares to its ``k`` nearest matches in image 1 (itself included,
    :func:`matching.correlation.local_affine`); the identity where they are fewer than 4, nearly
    collinear (spread below 1 px) or give a degenerate map (determinant outside [1/4, 4] or
    negative)."""
    if min(k, len(x1)) < 4:
        return np.broadcast_to(np.eye(2), (len(x1), 2, 2)).copy()
    A = local_affine(x1, x2, k, min_spread_px=1.0)
    det = np.linalg.det(A)
    A[(det <= 0.25) | (det >= 4.0)] = np.eye(2)
    return A


def _seeded_start(f1: ImageFeatures, f2: ImageFeatures, seed: PairSeed, level: int, cams1: list[Camera],
                  cams2: list[Camera], options: PairOptions, rng: np.random.Generator, report: dict):
    """The start from a :class:`PairSeed`: ``level`` matched guided by the seed's matches and pose
    (as the start level matched again) and oriented; returns (matches, result, why) as :func:`_start`."""
    c1, c2 = cams1[level], cams2[level]
    x1, x2 = level_to_level(seed.x1, 0, level), level_to_level(seed.x2, 0, level)
    pose = seed.cam2_from_cam1
    pose = Rigid3(pose.rotation, pose.translation / np.linalg.norm(pose.translation))
    E = essential_from_pose(pose)
    n1, n2 = c1.cam_from_img(x1), c2.cam_from_img(x2)
    usable = np.isfinite(n1).all(axis=1) & np.isfinite(n2).all(axis=1)
    m = int(usable.sum())
    info = {"level": level, "seeded": True, "seed_matches": len(seed)}
    if m < 5:
        report["levels"].append(info)
        return None, None, f"the seed has {m} usable matches on level {level}, fewer than 5"
    x1, x2, n1, n2 = x1[usable], x2[usable], n1[usable], n2[usable]
    sampson = sampson_error(E, n1, n2, c1.focal, c2.focal)
    rms = float(np.sqrt(np.mean(sampson**2)))
    info["seed_sampson_rms_px"] = round(rms, 4)
    report["levels"].append(info)
    idx = np.full(m, -1, np.intp)
    seeds = _LevelMatches(level, idx, idx.copy(), x1, x2, _local_affines(x1, x2),
                          np.broadcast_to(np.eye(2), (m, 2, 2)).copy(), np.ones(m), np.zeros(m))
    result = TwoViewResult(True, "essential", cam2_from_cam1=pose, essential_pose=pose, E=E / np.linalg.norm(E),
                           inlier_mask=np.ones(m, bool), sampson_rms_px=rms, message="seed")
    matches, result, why = _start_again(f1, f2, seeds, result, cams1, cams2, options, rng, report,
                                        f"the seed level {level}")
    if not why:
        report["start_level"] = level
    return matches, result, why


def _check_camera(name: str, camera, features: ImageFeatures) -> None:
    _check_type(name, camera, Camera)
    if (camera.height, camera.width) != features.shape:
        raise ValueError(f"{name}: is {camera.width} x {camera.height} px, "
                         f"the image is {features.shape[1]} x {features.shape[0]} px")


def match_pair(features1: ImageFeatures, features2: ImageFeatures, camera1: Camera, camera2: Camera,
               options: PairOptions | None = None, rng: np.random.Generator | None = None,
               seed: PairSeed | None = None) -> PairMatches:
    """Match and orient an image pair down the pyramid (see the module docstring).

    Parameters
    ----------
    features1, features2 : from :func:`prepare_image`
    camera1, camera2 : the cameras of the level-0 images (same size as them)
    options : :class:`PairOptions`
    rng : seeded generator for the robust estimation (default: from ``options.two_view.seed``)
    seed : a start known from elsewhere (:class:`PairSeed`, e.g. the pair matched the other way
        round): the all-against-all start is then skipped, ``options.seed_level`` is matched guided
        by it

    Returns
    -------
    :class:`PairMatches`: the inliers of the final orientation, on level 0; zero matches and
    ``report["reason"]`` when the pair cannot be matched or oriented.
    """
    opt = PairOptions() if options is None else options
    _check_type("options", opt, PairOptions)
    _check_type("features1", features1, ImageFeatures)
    _check_type("features2", features2, ImageFeatures)
    _check_camera("camera1", camera1, features1)
    _check_camera("camera2", camera2, features2)
    rng = np.random.default_rng(opt.two_view.seed) if rng is None else rng
    _check_type("rng", rng, np.random.Generator)
    t_start = time.perf_counter()
    report: dict = {"levels": []}

    def done(result: PairMatches) -> PairMatches:
        report["seconds"] = round(time.perf_counter() - t_start, 4)
        return result

    if seed is not None:
        _check_type("seed", seed, PairSeed)
    start = _start_level(features1, features2, opt)
    if start is None:
        return done(PairMatches.failed(report, f"finest_level {opt.finest_level} is above the pyramids' common levels"))
    if seed is not None and opt.seed_level is not None:
        top = min(len(features1.pyramid), len(features2.pyramid)) - 1
        start = max(min(opt.seed_level, top), opt.finest_level)
    cams1 = [camera1.scaled(0.5**lv) for lv in range(start + 1)]
    cams2 = [camera2.scaled(0.5**lv) for lv in range(start + 1)]
    if seed is not None:
        report["seeded"] = True
        matches, result, why = _seeded_start(features1, features2, seed, start, cams1, cams2, opt, rng, report)
    else:
        matches, result, why = _start(features1, features2, start, cams1, cams2, opt, rng, report)
    if why:
        return done(PairMatches.failed(report, why, result))
    start = report["start_level"]
    last_all, last_result = matches, result
    last = matches.subset(result.inlier_mask)

    for level in range(start - 1, opt.finest_level - 1, -1):
        t_level = time.perf_counter()
        matches, info = _guided_level(features1, features2, level, last, last_result, cams1, cams2, opt)
        info = {"level": level, "guided": True, **info}
        report["levels"].append(info)
        t0 = time.perf_counter()
        result = _orient(matches.x1, matches.x2, cams1[level], cams2[level], opt, rng)
        _record_orientation(info, result, t0)
        info["seconds"] = round(time.perf_counter() - t_level, 4)
        if result is None or not result.success or result.num_inliers < opt.min_matches:
            info["stopped"] = _why_not_oriented(result, len(matches.x1), opt.min_matches)
            log.info("match_pair: descent stopped on level %d (%s); level %d is the last matched", level,
                     info["stopped"], last.level)
            break
        last_all, last_result = matches, result
        last = matches.subset(result.inlier_mask)
    report["last_level"] = last.level
    return done(_finish(features1, features2, last_all, last_result, camera1, camera2, opt, rng, report))


def _track(f1: ImageFeatures, f2: ImageFeatures, last: _LevelMatches, options: PairOptions):
    """The matches ``last`` carried to level 0, tracked by LSM (``options.lsm``) on the levels between.

    Returns
    -------
    x1, x2 : (M, 2) level-0 pixels, the carried template centres and the tracked positions
    A : (M, 2, 2) affine parts
    alive : (M,) the track passed every level above 0
    failed : level (str) -> tracks lost there
    """
    if last.level == 1:
        x1, x2, A, alive, failed = last.x1, last.x2, last.A, np.ones(len(last.x1), bool), {}
    else:  # levels 1..l-1 are the pyramid ``levels[1:]`` with the same convention, so track_to_level0 ends on level 1
        track = track_to_level0(list(f1.pyramid.levels[1:]), list(f2.pyramid.levels[1:]), to_finer_level(last.x1),
                                to_finer_level(last.x2), last.A, last.level - 2, TrackOptions(lsm=options.lsm))
        alive = track.success
        x1 = track.x1
        x2, A = np.where(alive[:, None], track.x2, 0.0), np.where(alive[:, None, None], track.A, np.eye(2))
        failed = {str(lv + 1): int(np.sum(track.level_failed == lv)) for lv in np.unique(track.level_failed[~alive])}
    return to_finer_level(x1), to_finer_level(x2), A, alive, failed


def _finish(f1: ImageFeatures, f2: ImageFeatures, last_all: _LevelMatches, last_result: TwoViewResult,
            camera1: Camera, camera2: Camera, options: PairOptions, rng: np.random.Generator,
            report: dict) -> PairMatches:
    """The last matched level's matches (all, with their orientation ``last_result``) on level 0: its
    orientation's inliers are tracked to level 0 and the pair oriented there, unless it is level 0."""
    t0 = time.perf_counter()
    if last_all.level == 0:
        last = last_all
        x1, x2, cov, ccc, sigma = last.x1, last.x2, last.cov, last.ccc, last.sigma
        keep = np.ones(len(x1), bool)
        result = last_result
        report["final"] = {"candidates": len(x1), "tracked": False}
    else:
        last = last_all.subset(last_result.inlier_mask)
        x1, x2, A, alive, failed = _track(f1, f2, last, options)
        res = least_squares_match(f1.pyramid[0], f2.pyramid[0], x1[alive], x2[alive], A[alive],
                                 _level_lsm(options, 0, f1))
        failed["0"] = int(np.sum(~res.success))
        keep = alive.copy()
        keep[alive] = res.success
        x1 = x1[keep]
        x2, cov, ccc, sigma = res.x2[res.success], res.cov[res.success], res.ccc[res.success], res.sigma[res.success]
        report["final"] = {"candidates": len(x1), "tracked": True, "track_failed_per_level": failed,
                           "seconds_tracking": round(time.perf_counter() - t0, 4)}
        t1 = time.perf_counter()
        result = _orient(x1, x2, camera1, camera2, options, rng)
        _record_orientation(report["final"], result, t1)
        if result is None or not result.success:
            why = _why_not_oriented(result, len(x1), options.min_matches)
            return PairMatches.failed(report, f"no orientation on level 0: {why}", result)
    report["final"].update(two_view=result.report())
    inl = result.inlier_mask
    level = last.src[keep][inl]
    report["matches"] = int(inl.sum())
    return PairMatches(x1[inl], x2[inl], cov[inl], ccc[inl], sigma[inl], last.i1[keep][inl], last.i2[keep][inl], level,
                       result, report)
