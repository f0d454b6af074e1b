"""Downward camera: intrinsics, camera-IMU mount, a periodic textured ground plane, and rendering.

Frames are rendered by mapping every image pixel through the (optionally distorted) pinhole model
to a ray, intersecting the ray with the ground plane z = 0 (world ENU) through the true camera pose,
and sampling the ground texture there (``cv2.remap``/``cv2.warpPerspective`` with wrap-around borders,
from a mip level matched to the ground sampling distance). Camera frame: OpenCV optical convention
(x right, y down, z along the optical axis).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from pipeline.so3 import quat_from_matrix


@dataclass(frozen=True)
class PinholeCamera:
    """Pinhole intrinsics [px] with plumb_bob (radtan) distortion ``(k1, k2, p1, p2, k3)``."""

    width: int = 640
    height: int = 480
    fx: float = 420.0
    fy: float = 420.0
    cx: float = 319.5
    cy: float = 239.5
    distortion: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.distortion, dtype=np.float64)

    @property
    def distorted(self) -> bool:
        return bool(np.any(self.dist != 0.0))

    def as_dict(self) -> dict:
        return {
            "camera_model": "pinhole",
            "intrinsics": [self.fx, self.fy, self.cx, self.cy],
            "distortion_model": "radtan",
            "distortion_coeffs": list(self.distortion[:4]) if self.distortion[4] == 0 else list(self.distortion),
            "plumb_bob_coeffs": list(self.distortion),
            "resolution": [self.width, self.height],
        }


#: Camera axes in the body (FLU) frame for a camera looking straight down with the image top
#: towards the vehicle's nose: x_cam = -y_body (right), y_cam = -x_body (back), z_cam = -z_body (down).
R_BODY_CAM_DOWN = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


@dataclass(frozen=True)
class CameraMount:
    """Camera-IMU extrinsics and clock offset.

    ``R_body_cam`` rotates camera coordinates into the body frame; ``lever_arm_m`` is the camera
    centre in the body frame. ``time_offset_s`` follows Kalibr: t_imu = t_cam + timeshift_cam_imu.
    """

    R_body_cam: np.ndarray = field(default_factory=lambda: R_BODY_CAM_DOWN.copy())
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.array([0.05, -0.02, -0.08]))
    time_offset_s: float = 0.0

    @property
    def T_cam_imu(self) -> np.ndarray:
        """4x4 transform taking IMU (body) coordinates to camera coordinates (Kalibr's T_cam_imu)."""
        T = np.eye(4)
        T[:3, :3] = self.R_body_cam.T
        T[:3, 3] = -self.R_body_cam.T @ self.lever_arm_m
        return T

    def as_dict(self) -> dict:
        q = quat_from_matrix(self.R_body_cam)
        return {
            "R_body_cam": self.R_body_cam.tolist(),
            "q_body_cam_wxyz": q.tolist(),
            "lever_arm_m": self.lever_arm_m.tolist(),
            "T_cam_imu": self.T_cam_imu.tolist(),
            "timeshift_cam_imu_s": self.time_offset_s,
        }


def misaligned_mount(misalignment_deg: float, lever_arm_m, time_offset_s: float,
                     rng: np.random.Generator) -> CameraMount:
    """The nominal downward mount rotated by a random small misalignment of the given size."""
    from pipeline.so3 import quat_from_rotvec, quat_to_matrix

    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    R_err = quat_to_matrix(quat_from_rotvec(np.radians(misalignment_deg) * axis))
    return CameraMount(R_body_cam=R_err @ R_BODY_CAM_DOWN, lever_arm_m=np.asarray(lever_arm_m, dtype=float),
                       time_offset_s=float(time_offset_s))


@dataclass(frozen=True)
class GroundTexture:
    """A periodic ground texture with a mip pyramid; level k has texel size ``texel_m * 2**k``."""

    levels: tuple[np.ndarray, ...]
    texel_m: float
    # Fine detail (grain, grass blades) at texel_m / DETAIL_FACTOR, blended in where the camera is so
    # close that level 0 is magnified (on the ground, landing): deviations [DN] offset by 128.
    detail: np.ndarray | None = None

    @property
    def period_m(self) -> float:
        return self.levels[0].shape[1] * self.texel_m


GROUNDS = ("natural", "grass")
DETAIL_FACTOR = 16


def make_ground_texture(size_px: int = 2048, texel_m: float = 0.06, seed: int = 0,
                        style: str = "natural") -> GroundTexture:
    """Seamlessly periodic ground. ``natural``: 1/f noise shaped into fields, tracks and clutter, full
    contrast. ``grass``: what a nadir photo of a mown lawn shows (:func:`_grass`), low contrast and
    self-similar, with paths, tree crowns and their shadows.

    Natural images have amplitude spectra close to 1/f; filtering white noise in the Fourier domain
    gives a periodic image at once. A second, coarser field is thresholded into patches with hard
    edges so that corners exist at every scale.
    """
    if style not in GROUNDS:
        raise ValueError(f"unknown ground {style!r}; choose one of {', '.join(GROUNDS)}")
    rng = np.random.default_rng(seed)
    fy = np.fft.fftfreq(size_px)[:, None]
    fx = np.fft.rfftfreq(size_px)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    lowpass = np.exp(-(f / 0.35) ** 2)  # suppress content near Nyquist so bilinear sampling does not alias

    def field_with(exponent: float) -> np.ndarray:
        spec = np.fft.rfft2(rng.standard_normal((size_px, size_px)).astype(np.float32))
        img = np.fft.irfft2(spec * lowpass / f**exponent, s=(size_px, size_px))
        return (img - img.mean()) / img.std()

    if style == "grass":
        tex = _pyramid(_grass(size_px, texel_m, rng, field_with), texel_m)
        return _with_detail(tex, rng, 8.0)
    fine = field_with(1.0)
    patches = np.tanh(3.0 * field_with(1.6))
    img = 0.55 * patches + 0.45 * fine
    img = (img - img.min()) / (img.max() - img.min())
    base = np.clip(img * 235.0 + 10.0, 0, 255).astype(np.uint8)
    return _with_detail(_pyramid(cv2.equalizeHist(base), texel_m), rng, 20.0)


def _with_detail(tex: GroundTexture, rng: np.random.Generator, amplitude_dn: float, size_px: int = 1024) -> GroundTexture:
    """The texture with a periodic detail tile of 1/f^0.7 noise (std ``amplitude_dn``)."""
    fy = np.fft.fftfreq(size_px)[:, None]
    fx = np.fft.rfftfreq(size_px)[None, :]
    f = np.sqrt(fx * fx + fy * fy)
    f[0, 0] = 1.0
    spec = np.fft.rfft2(rng.standard_normal((size_px, size_px)).astype(np.float32))
    img = np.fft.irfft2(spec * np.exp(-(f / 0.35) ** 2) / f**0.7, s=(size_px, size_px))
    img = (img - img.mean()) / img.std() * amplitude_dn
    return GroundTexture(tex.levels, tex.texel_m, np.clip(img + 128.0, 0, 255).astype(np.uint8))


def _pyramid(base: np.ndarray, texel_m: float) -> GroundTexture:
    levels = [base]
    while levels[-1].shape[0] > 64:
        h, w = levels[-1].shape
        levels.append(cv2.resize(levels[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return GroundTexture(levels=tuple(levels), texel_m=float(texel_m))


def _grass(size_px: int, texel_m: float, rng: np.random.Generator, field_with) -> np.ndarray:
    """A mown lawn seen from above: low-contrast grass (nearly white noise at the blade scale, +-6 DN,
    over +-8 DN of slow 1/f^1.5 patchiness: the same at every place, so patches look alike), faint
    mowing stripes, a few light paths with soft edges, and tree crowns with the shadows they cast
    (dark, soft-edged, all towards the same side). Periodic like the natural ground (shapes drawn
    with wrap-around)."""
    n = size_px
    img = 105.0 + 6.0 * field_with(0.3) + 8.0 * field_with(1.5)
    yy, xx = np.mgrid[0:n, 0:n].astype(np.float32)
    stripe_px = max(int(round(1.5 / texel_m)), 4)  # 1.5-m mower passes, alternately lighter and darker
    k = max(int(round(n / (2 * stripe_px))), 1)
    img += 4.0 * np.sign(np.sin(np.pi * k * xx / n * 2.0)) * 0.5
    paths = np.zeros((n, n), np.float32)
    for _ in range(3):
        # A path: a periodic sinuous line across the tile, 1-2 m wide.
        phase, amp = rng.uniform(0, 2 * np.pi), rng.uniform(0.05, 0.15) * n
        centre = rng.uniform(0, n) + amp * np.sin(2 * np.pi * xx / n + phase)
        d = np.abs(((yy - centre) + n / 2) % n - n / 2) if rng.random() < 0.5 else \
            np.abs(((xx - centre.T) + n / 2) % n - n / 2)
        width = rng.uniform(1.0, 2.0) / texel_m
        paths = np.maximum(paths, np.clip(1.0 - (d - width / 2) / (0.3 / texel_m), 0.0, 1.0))
    img = img * (1.0 - paths) + paths * (150.0 + 5.0 * field_with(0.5))
    crowns = np.zeros((n, n), np.uint8)
    shadows = np.zeros((n, n), np.uint8)
    sun = rng.uniform(0, 2 * np.pi)
    for _ in range(int(rng.integers(8, 16))):
        cx, cy = rng.uniform(0, n, 2)
        r = rng.uniform(2.0, 4.0) / texel_m
        sx, sy = 1.6 * r * np.cos(sun), 1.6 * r * np.sin(sun)
        for ox in (-n, 0, n):
            for oy in (-n, 0, n):
                cv2.ellipse(shadows, (int(cx + sx + ox), int(cy + sy + oy)), (int(1.6 * r), int(r)),
                            float(np.degrees(sun)), 0, 360, 255, -1)
                cv2.circle(crowns, (int(cx + ox), int(cy + oy)), int(r), 255, -1)
    soft = max(int(0.4 / texel_m) | 1, 3)
    shadow = cv2.GaussianBlur(shadows, (soft, soft), 0).astype(np.float32) / 255.0
    crown = cv2.GaussianBlur(crowns, (soft, soft), 0).astype(np.float32) / 255.0
    img = img * (1.0 - 0.45 * shadow)
    img = img * (1.0 - crown) + crown * (60.0 + 14.0 * field_with(0.8))
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class FrameRenderer:
    """Renders the ground as seen by ``camera`` mounted by ``mount`` on a body at a given pose."""

    camera: PinholeCamera
    mount: CameraMount
    texture: GroundTexture
    noise_std: float = 2.0  # sensor noise [DN]
    vignetting: float = 0.25  # relative fall-off at the image corner
    _canvas: tuple | None = field(init=False, default=None)
    _vignette: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        cam = self.camera
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
        self._canvas = None
        if cam.distorted:
            # Render an ideal pinhole image on a canvas large enough for every distorted pixel's ray,
            # then apply the fixed distortion with one precomputed remap (fixed-point maps: fast).
            pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-10)
            und = cv2.undistortPoints(pts, cam.K, cam.dist, None, None, criteria=crit).reshape(-1, 2)
            ui = cam.fx * und[:, 0] + cam.cx
            vi = cam.fy * und[:, 1] + cam.cy
            pad_x = int(np.ceil(max(-ui.min(), ui.max() - (cam.width - 1), 0.0))) + 2
            pad_y = int(np.ceil(max(-vi.min(), vi.max() - (cam.height - 1), 0.0))) + 2
            K_canvas = cam.K.copy()
            K_canvas[0, 2] += pad_x
            K_canvas[1, 2] += pad_y
            mx = (ui + pad_x).astype(np.float32).reshape(cam.height, cam.width)
            my = (vi + pad_y).astype(np.float32).reshape(cam.height, cam.width)
            m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            self._canvas = (K_canvas, (cam.width + 2 * pad_x, cam.height + 2 * pad_y), m1, m2)
        r2 = ((u - cam.cx) / cam.cx) ** 2 + ((v - cam.cy) / cam.cy) ** 2
        self._vignette = (1.0 - self.vignetting * r2 / 2.0).astype(np.float32)

    def camera_pose(self, R_wb: np.ndarray, p_wb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World pose of the camera: R_world_cam, camera centre in world."""
        return R_wb @ self.mount.R_body_cam, p_wb + R_wb @ self.mount.lever_arm_m

    def ground_homography(self, R_wc: np.ndarray, p_wc: np.ndarray) -> np.ndarray:
        """H mapping ground-plane coordinates (X, Y, 1) [m] to normalised camera coordinates."""
        R_cw = R_wc.T
        return R_cw @ np.column_stack([np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), -p_wc])

    def _sample(self, tex: np.ndarray, texel: float, p_wc: np.ndarray, H_norm_ground: np.ndarray) -> np.ndarray:
        """The periodic texture ``tex`` of texel size ``texel`` [m] seen through H, as float32."""
        cam = self.camera
        period = tex.shape[1] * texel
        # Texture coordinates: column along +X (east), row along -Y (north up); the origin is moved by
        # whole periods next to the camera so that coordinates stay small (remap uses 16-bit integers).
        ox = p_wc[0] - np.mod(p_wc[0], period)
        oy = p_wc[1] - np.mod(p_wc[1], period)
        A = np.array([[1.0 / texel, 0.0, -ox / texel], [0.0, -1.0 / texel, oy / texel], [0.0, 0.0, 1.0]])
        M = A @ np.linalg.inv(H_norm_ground)  # normalised coordinates -> texture pixels
        if self._canvas is None:
            img = cv2.warpPerspective(tex, M @ np.linalg.inv(cam.K), (cam.width, cam.height),
                                      flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)
        else:
            K_canvas, size, m1, m2 = self._canvas
            ideal = cv2.warpPerspective(tex, M @ np.linalg.inv(K_canvas), size,
                                        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_WRAP)
            img = cv2.remap(ideal, m1, m2, interpolation=cv2.INTER_LINEAR)
        return img.astype(np.float32)

    def render(self, R_wb: np.ndarray, p_wb: np.ndarray, gain: float = 1.0,
               rng: np.random.Generator | None = None) -> np.ndarray:
        """One mono8 frame for body attitude ``R_wb`` (body->world) and position ``p_wb`` [m]."""
        cam = self.camera
        R_wc, p_wc = self.camera_pose(R_wb, p_wb)
        height = max(p_wc[2], 1e-3)
        gsd = height / max(cam.fx, cam.fy)
        level = int(np.clip(np.floor(np.log2(max(gsd / self.texture.texel_m, 1.0))), 0, len(self.texture.levels) - 1))
        H_norm_ground = self.ground_homography(R_wc, p_wc)
        out = self._sample(self.texture.levels[level], self.texture.texel_m * 2**level, p_wc, H_norm_ground)
        # Close to the ground level 0 is magnified into blur; the detail tile adds what a real
        # surface shows there (fading out as the ground sampling distance reaches the texel).
        detail = self.texture.detail
        weight = 1.0 - 4.0 * gsd / self.texture.texel_m  # from 0 at a quarter-texel GSD (6 m at 0.06 m, f 420)
        if detail is not None and weight > 0.0:
            d = self._sample(detail, self.texture.texel_m / DETAIL_FACTOR, p_wc, H_norm_ground)
            out += np.float32(weight) * (d - np.float32(128.0))
        out *= self._vignette * np.float32(gain)
        if rng is not None and self.noise_std > 0:
            # cv2.randn is ~10x faster than numpy here; seeding it from our generator keeps runs reproducible.
            cv2.setRNGSeed(int(rng.integers(2**31)))
            noise = np.empty_like(out)
            cv2.randn(noise, 0.0, float(self.noise_std))
            out += noise
        np.clip(out, 0.0, 255.0, out=out)
        return (out + 0.5).astype(np.uint8)


@dataclass
class ExposureModel:
    """Auto-exposure gain: a slow oscillation plus occasional abrupt steps (light changes)."""

    amplitude: float = 0.12
    period_s: float = 45.0
    step_rate_hz: float = 1.0 / 30.0
    step_size: float = 0.15
    seed: int = 0
    _steps: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        rng = np.random.default_rng(self.seed)
        n = 1000
        times = np.cumsum(rng.exponential(1.0 / self.step_rate_hz, n)) if self.step_rate_hz > 0 else np.zeros(0)
        sizes = rng.uniform(-self.step_size, self.step_size, times.shape[0])
        self._steps = np.stack([times, sizes], axis=1) if times.size else np.zeros((0, 2))

    def gain(self, t_s: float) -> float:
        g = 1.0 + self.amplitude * np.sin(2 * np.pi * t_s / self.period_s)
        if self._steps.size:
            active = self._steps[:, 0] <= t_s
            # Each step decays over ~3 s as the auto-exposure adapts.
            g += float(np.sum(self._steps[active, 1] * np.exp(-(t_s - self._steps[active, 0]) / 3.0)))
        return float(max(g, 0.2))
