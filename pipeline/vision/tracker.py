"""Sparse tracks: corners followed frame to frame by pyramidal Lucas-Kanade.

Corners (Shi-Tomasi) are detected when the live tracks run low, away from existing ones, and when
the tracks no longer cover the image: a climb (the image zooms out) or a turn herds the surviving
tracks together, and tracks bunched in one part of the image cannot tell a rotation from a
translation. Then the tracks of crowded cells are thinned (the oldest kept) and new corners are
detected in the empty ones. Each
step starts Lucas-Kanade from a predicted position (the gyro's rotation mapped through the camera
model, when given), so a small window and one pyramid level suffice even in fast turns; a
forward-backward check drops tracks that do not come back to where they started.

Tracks are renewed by age. Lucas-Kanade follows the texture of its whole window, not the point it
started on: where the image rotates or zooms, each step's error moves the tracked point a little
off its feature, and under rotation that offset becomes an error of the same sign in every later
step (a point an offset r from the texture it follows moves by (R - I) r too much). On the
simulated flights tracks kept for minutes (from the still start, through the climb) under-turned
a 360-deg hover turn by 0.37 deg (-0.1 %); renewed after 1.5 s, by 0.05 deg, and the median pair
error fell from 0.0045 to 0.0030 deg (lawn 0.0088 to 0.0070). The renewal is by cohorts, the oldest
every ``refresh_frames``, so that a keyframe never loses all its tracks at once; it costs one
goodFeaturesToTrack every 10 frames.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np


#: The turn a frame [deg] from which the previous frame is turned before tracking (FlowConfig.warp_turn_deg)
#: and below which a warp is applied as a zoom alone (TrackerConfig.resize_turn_deg): one value, so
#: that no turn the flow leaves unwarped is warped, nor one it warps left out.
TURN_WARP_DEG = 0.25


@dataclass
class TrackerConfig:
    max_tracks: int = 200
    min_tracks: int = 100  # re-detect below this
    quality: float = 0.01
    min_distance: int = 12
    block_size: int = 7
    window: int = 21  # low-contrast ground (a lawn) needs the larger window: median error 0.018 -> 0.013 deg
    check_window: int = 11  # the forward-backward check's window
    levels: int = 1  # pyramid levels above the base (with a good prediction, one is enough)
    levels_unpredicted: int = 3
    # A track whose forward-backward error (the large window forward, the small one back) exceeds this
    # is dropped. Such tracks are biased, and the same way along the motion: at 1 px, a constant 5 m/s
    # flight at 25 m rendered by the simulator (no rotation, no distortion) gave pairs whose rotation
    # across the translation erred by -0.0044 deg on average (0.0046 deg median error); at 0.5 / 0.3 /
    # 0.1 px by -0.0027 / -0.0015 / -0.0003 (median 0.0036 / 0.0024 / 0.0014). On simulated flights the
    # fixed part of the rotation-translation trade went from 0.0038 to 0.0016 deg a pair (coupled 42).
    # 0.2 lost tracks on the lawn (pairs ok 0.95 -> 0.77); 0.3 keeps them (0.94).
    fb_threshold_px: float = 0.3
    border_px: int = 8
    lk_iterations: int = 10
    lk_epsilon_px: float = 0.01  # Lucas-Kanade stops when its step is below this
    retry_frames: int = 10  # after a detection that found little, wait this many frames before the next
    grid: tuple[int, int] = (4, 3)  # coverage cells across x and y
    min_coverage: float = 0.75  # re-detect when fewer of the cells than this hold a track
    # Every refresh_frames the oldest cohort of tracks is replaced by new corners, so that none lives
    # longer than max_age_frames (refresh_frames 0: tracks live until lost): 1.5 s at 20 fps, in
    # three cohorts. Nine simulated flights, fused total RMSE summed: 3.8 deg at 1.5 s, 4.3-4.6 at
    # 2-3 s, 5.2 for tracks kept until lost. A keyframe's baseline then often ends early (its
    # tracks renewed): 0.5-1 s, with somewhat fewer ground normals (115-206 a flight, 146-242 before).
    max_age_frames: int = 30
    refresh_frames: int = 10
    # With the gyro's prediction, the previous pair's residual image motion (the camera's translation,
    # which the gyro cannot see) is added to the next guess: the guess is then good to the change of
    # velocity in one frame, and Lucas-Kanade runs on the base level alone (no pyramid: a third of
    # its cost). Where more than retrack_lost_share of the tracks fail that way, the frame is tracked
    # again with the pyramid (levels). Off by default: on the natural ground it tracks as the pyramid
    # does (0.03 px) for ~10 % of the flow's time, but on the lawn (self-similar grass) the base level
    # lands some tracks in other minima, and seed 3's fused yaw went 0.208 -> 0.296 deg (session 11).
    carry_translation: bool = False
    retrack_lost_share: float = 0.2
    # A warp turning by less than this is applied as a resize and a whole-pixel shift
    # (similarity_warped): the flow asks for a turning warp from TURN_WARP_DEG a frame, so below it the
    # warp is for a zoom, and the turn left to Lucas-Kanade is one it meets unwarped anyway.
    resize_turn_deg: float = TURN_WARP_DEG
    # A warp that turns without zooming (its scale within this of 1: the hover's yaw spins, most of
    # the turning warps) is bilinear; one that zooms stays bicubic (KltTracker.step says why).
    bilinear_turn_scale: float = 0.002


def similarity_warped(img: np.ndarray, warp: np.ndarray, resize_turn_rad: float,
                      bilinear_scale: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """``img`` warped by about the similarity ``warp`` (2, 3), bicubic, its edge pixels repeated; and
    the affine map (2, 3) it was warped by exactly. A turn whose scale is within ``bilinear_scale``
    of 1 is warped bilinearly instead (warpAffine's bilinear path is vectorised: 0.27 against 2.1 ms).

    Where the similarity turns by less than ``resize_turn_rad`` it is applied as a zoom alone: a
    bicubic cv2.resize and a shift by whole pixels, the map then differing from ``warp`` by its small
    turn and by under half a pixel of shift (which Lucas-Kanade takes up from the prediction). That is
    the same bicubic warp as warpAffine's by the map returned (to one grey level, on 0.01-0.6 % of the
    pixels), in a tenth of its time: cv2.resize is separable and vectorised, warpAffine's bicubic
    path is not (0.3 against 2.5 ms for a 640 x 480 frame)."""
    h, w = img.shape[:2]
    s = float(np.hypot(warp[0, 0], warp[1, 0]))
    if abs(np.arctan2(warp[1, 0], warp[0, 0])) >= resize_turn_rad or not 0.5 < s < 2.0:
        flags = cv2.INTER_LINEAR if abs(s - 1.0) < bilinear_scale else cv2.INTER_CUBIC
        return cv2.warpAffine(img, warp, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE), warp
    W, H = int(round(w * s)), int(round(h * s))
    sx, sy = W / w, H / h
    # cv2.resize maps pixel p to sx (p + 0.5) - 0.5; the shift o puts the image centre within half a
    # pixel of where the similarity puts it.
    c = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
    to = warp[:, :2] @ c + warp[:, 2]
    ox, oy = int(round(sx * (c[0] + 0.5) - 0.5 - to[0])), int(round(sy * (c[1] + 0.5) - 0.5 - to[1]))
    big = cv2.resize(img, (W, H), interpolation=cv2.INTER_CUBIC)
    left, top, right, bottom = max(-ox, 0), max(-oy, 0), max(ox + w - W, 0), max(oy + h - H, 0)
    if left or top or right or bottom:
        big = cv2.copyMakeBorder(big, top, bottom, left, right, cv2.BORDER_REPLICATE)
    out = np.ascontiguousarray(big[oy + top:oy + top + h, ox + left:ox + left + w])
    return out, np.array([[sx, 0.0, 0.5 * sx - 0.5 - ox], [0.0, sy, 0.5 * sy - 0.5 - oy]])


@dataclass
class TrackStep:
    """Tracks alive in both the previous and the current frame."""

    ids: np.ndarray
    prev: np.ndarray  # (n, 2) pixels in the previous frame
    cur: np.ndarray  # (n, 2) pixels in the current frame
    detected: int  # corners added on the previous frame before this step


@dataclass
class KltTracker:
    config: TrackerConfig = field(default_factory=TrackerConfig)
    _img: np.ndarray | None = None
    _pts: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32))
    _ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    _cohort: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # renewal each track was born in
    _next_id: int = 0
    _cooldown: int = 0
    _frame: int = 0  # frames given to step
    _renewal: int = 0  # renewals so far
    # The last step's good tracks: ids (ascending), positions and residuals to the gyro's prediction
    # (px); None: no predicted step before.
    _residual: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def _detect(self, img: np.ndarray) -> int:
        """Add corners of ``img`` away from the live tracks, to the newest cohort."""
        cfg = self.config
        want = cfg.max_tracks - self._pts.shape[0]
        if want <= 0:
            return 0
        mask = np.zeros(img.shape, np.uint8)
        b = cfg.border_px
        mask[b:-b, b:-b] = 255
        for x, y in self._pts:
            cv2.circle(mask, (int(x), int(y)), cfg.min_distance, 0, -1)
        new = cv2.goodFeaturesToTrack(img, want, cfg.quality, cfg.min_distance, mask=mask, blockSize=cfg.block_size)
        if new is None:
            return 0
        new = new.reshape(-1, 2).astype(np.float32)
        cohort = np.full(new.shape[0], self._renewal, np.int64)
        if cfg.refresh_frames and self._pts.shape[0] == 0:
            # A first detection (or one after every track was lost) is spread over the cohorts, as
            # if its corners had been found one renewal apart: otherwise they would all be renewed
            # together, and every keyframe open then would lose all its tracks at once.
            cohort -= np.arange(new.shape[0]) % self._cohorts
        self._pts = np.vstack([self._pts, new])
        self._ids = np.concatenate([self._ids, np.arange(self._next_id, self._next_id + new.shape[0])])
        self._cohort = np.concatenate([self._cohort, cohort])
        self._next_id += new.shape[0]
        return int(new.shape[0])

    def _cells(self, shape: tuple[int, ...]) -> np.ndarray:
        gx, gy = self.config.grid
        h, w = shape[:2]
        cx = np.clip((self._pts[:, 0] * (gx / w)).astype(np.int64), 0, gx - 1)
        cy = np.clip((self._pts[:, 1] * (gy / h)).astype(np.int64), 0, gy - 1)
        return cy * gx + cx

    def _covered(self, shape: tuple[int, ...]) -> float:
        gx, gy = self.config.grid
        if not self._pts.shape[0]:
            return 0.0
        return np.count_nonzero(np.bincount(self._cells(shape), minlength=gx * gy)) / (gx * gy)

    def _thin(self, shape: tuple[int, ...]) -> None:
        """Keep at most a fair share of tracks per cell (the oldest: lowest ids), so that detection
        has room to add corners where the image has none."""
        gx, gy = self.config.grid
        cap = max(self.config.max_tracks // (gx * gy), 4)
        cells = self._cells(shape)
        order = np.lexsort((self._ids, cells))  # by cell, oldest first within a cell
        sc = cells[order]
        starts = np.searchsorted(sc, sc, side="left")
        keep = np.zeros(cells.size, bool)
        keep[order[np.arange(sc.size) - starts < cap]] = True
        self._keep(keep)

    def _keep(self, keep: np.ndarray) -> None:
        self._pts, self._ids, self._cohort = self._pts[keep], self._ids[keep], self._cohort[keep]

    @property
    def _cohorts(self) -> int:
        return max(self.config.max_age_frames // max(self.config.refresh_frames, 1), 1)

    def step(self, img: np.ndarray, predict=None, warp: np.ndarray | None = None,
             levels: int | None = None) -> TrackStep | None:
        """Track into ``img``; ``predict(points) -> points`` gives starting positions (or None);
        ``warp`` (2, 3): the predicted image motion as a similarity, that the previous frame is warped
        by before Lucas-Kanade (or None); ``levels``: the pyramid levels for a predicted step, where
        the caller knows better than the config (None: ``config.levels``)."""
        cfg = self.config
        self._frame += 1
        if self._img is None:
            self._img = img
            self._detect(img)
            return None
        detected = 0
        self._cooldown = max(self._cooldown - 1, 0)
        if cfg.refresh_frames and self._frame % cfg.refresh_frames == 0:
            # The oldest cohort makes way for new corners (whatever the cooldown says): no track
            # lives longer than max_age_frames, and each renewal replaces about one cohort's share.
            self._renewal += 1
            old = self._cohort <= self._renewal - self._cohorts
            if old.any():
                self._keep(~old)
                detected = self._detect(self._img)
        sparse = self._pts.shape[0] < cfg.min_tracks
        if self._cooldown == 0 and (sparse or self._covered(self._img.shape) < cfg.min_coverage):
            if not sparse:
                self._thin(self._img.shape)
            detected += self._detect(self._img)
            if self._pts.shape[0] < cfg.min_tracks or self._covered(self._img.shape) < cfg.min_coverage:
                # Little texture here (ground too close, blur, a uniform patch): detection is the
                # costly half of tracking, so do not retry on every frame.
                self._cooldown = cfg.retry_frames
        if self._pts.shape[0] == 0:
            self._img, self._residual = img, None
            return TrackStep(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), detected)
        prev = self._pts.reshape(-1, 1, 2)
        src = self._img
        if warp is not None and predict is not None:
            # Lucas-Kanade's window only translates: where the image turns between frames (a yaw
            # spin turns a downward camera's image about its centre) the window's texture turns
            # within it, and the track slips back against the turn, a bias of one sign in every
            # pair (the flow under-turned hover spins by 0.03-0.05 %); where it zooms (a climb near
            # the ground) the texture scales within it, and every track leans. The previous frame
            # turned (and scaled) by the prediction first leaves Lucas-Kanade the residual only.
            # Bicubic: the bilinear warp smooths the previous frame by a sub-pixel phase that varies
            # over the image, which the current frame is not, and through a climb's warped frames
            # the keyframes' tracks drifted: on 27 simulated flights 11 ground normals over
            # climbing baselines erred by more than 4 sigma (up to 2.5 deg), against 1 bicubic.
            # A turn without a zoom is warped bilinearly all the same: on 11 flights (the demo's
            # spins, lawns, every dynamics kind) the flow's median and p99 errors were unchanged
            # to 0.0001 deg and the fused RMSE summed 2.40 -> 2.33 deg, for a tenth of the time.
            src, warp = similarity_warped(self._img, warp, np.radians(cfg.resize_turn_deg), cfg.bilinear_turn_scale)
            prev = (self._pts @ warp[:, :2].T.astype(np.float32) + warp[:, 2].astype(np.float32)).reshape(-1, 1, 2)
        if predict is not None:
            rotated = np.asarray(predict(self._pts), np.float32).reshape(-1, 2)  # the gyro's part
            carried = cfg.carry_translation and self._residual is not None
            guess = (rotated + self._carried(self._ids, self._pts) if carried else rotated).reshape(-1, 1, 2)
            c, good = self._track(src, img, prev, guess, 0 if carried else (cfg.levels if levels is None else levels))
            if carried and good.mean() < 1.0 - cfg.retrack_lost_share:
                c, good = self._track(src, img, prev, guess, cfg.levels)
            # Kept only for the carry (off by default): no indexing on the hot path otherwise.
            self._residual = ((self._ids[good], c[good], c[good] - rotated[good])
                              if cfg.carry_translation and good.sum() >= 10 else None)
        else:
            c, good = self._track(src, img, prev, None, cfg.levels_unpredicted)
            self._residual = None
        out = TrackStep(self._ids[good], self._pts[good].astype(np.float64), c[good].astype(np.float64), detected)
        self._pts = c[good].astype(np.float32)
        self._ids = self._ids[good]
        self._cohort = self._cohort[good]
        self._img = img
        return out

    def _carried(self, ids: np.ndarray, pts: np.ndarray) -> np.ndarray:
        """Each track's residual image motion in the last step (its translation and zoom, which the
        gyro does not predict); for tracks new since then, an affine function of the position fitted
        to the others' (a climb's zoom grows with the distance from the centre). (n, 2) px."""
        res_ids, res_at, res = self._residual
        pos = np.minimum(np.searchsorted(res_ids, ids), res_ids.size - 1)
        seen = res_ids[pos] == ids
        out = np.empty((ids.size, 2), np.float32)
        out[seen] = res[pos[seen]]
        if not seen.all():
            A = np.column_stack([res_at, np.ones(res_at.shape[0])])
            coef = np.linalg.lstsq(A, res, rcond=None)[0]
            out[~seen] = np.column_stack([pts[~seen], np.ones(int((~seen).sum()))]) @ coef
        return out

    def _track(self, src: np.ndarray, img: np.ndarray, prev: np.ndarray, guess: np.ndarray | None,
               levels: int) -> tuple[np.ndarray, np.ndarray]:
        """Lucas-Kanade from ``src`` at ``prev`` into ``img`` (from ``guess`` when given) and the
        forward-backward check: the positions (n, 2) in ``img`` and which tracks are good."""
        cfg = self.config
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.lk_iterations, cfg.lk_epsilon_px)
        win = (cfg.window, cfg.window)
        if guess is not None:
            cur, st, _ = cv2.calcOpticalFlowPyrLK(src, img, prev, guess.copy(), winSize=win, maxLevel=levels,
                                                  criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        else:
            cur, st, _ = cv2.calcOpticalFlowPyrLK(src, img, prev, None, winSize=win, maxLevel=levels, criteria=crit)
        # The backward check starts at the original positions, a fraction of a pixel away for a good
        # track: no pyramid is needed for it (a track that needs one has failed anyway).
        # It only has to say whether the track came back, not where to a tenth of a pixel: the small
        # window does that for a third of the large one's cost.
        bwin = (cfg.check_window, cfg.check_window)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(img, src, cur, prev.copy(), winSize=bwin, maxLevel=0,
                                                criteria=crit, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        fb = np.linalg.norm((back - prev).reshape(-1, 2), axis=1)
        h, w = img.shape[:2]
        c = cur.reshape(-1, 2)
        inside = (c[:, 0] >= 0) & (c[:, 1] >= 0) & (c[:, 0] < w - 1) & (c[:, 1] < h - 1)
        return c, (st.ravel() == 1) & (st2.ravel() == 1) & (fb < cfg.fb_threshold_px) & inside

    def flatten(self, gain: np.ndarray) -> None:
        """Apply a flat field to the last frame (the next is tracked from it), as to the frames after."""
        if self._img is not None:
            self._img = cv2.multiply(self._img, gain, dtype=cv2.CV_8U)

    def drop(self, ids: np.ndarray) -> None:
        """Forget tracks found to be outliers (so they do not poison the next pairs)."""
        self._keep(~np.isin(self._ids, ids))
