"""The frame reader's decodes straight from a PNG's rows (app/rgbd/tum.py) give exactly the images of the long way:

- level-1 grey of an 8-bit grey / RGB / RGBA PNG (``_png_decode_half``: unfilter, OpenCV's BGR->grey and the
  pyramid's 2x2 mean fused) equals ``cv2.cvtColor`` of the decoded image, to float32, ``pyramid.downscale``;
- level-1 depth of a 16-bit PNG (unfilter, metres, mean of valid depths fused) equals decoding, converting and
  ``downscale``;
- a 'reproject' registration straight from the rows (``_png_decode_reprojected``) equals ``register_depth`` of
  the decoded uint16 image, and the branch-free z-buffer equals an independent sorting z-buffer with the same
  arithmetic on points outside the image and behind the camera;
- every filter type, odd and even sizes, real TUM and 7-Scenes files, ``read_frame_at_level`` at levels 1-3;
- anything the fused decoders do not read goes the old way with the old errors (DataError naming the file).
"""
from __future__ import annotations

import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import data_root_path, require_data
from test_rgbd_png_decode import FILTERS  # every PNG filter type, and libpng's per-row mix

from app.core.errors import DataError
from app.experiment import load_config
from app.rgbd import tum
from app.rgbd.frontend.pyramid import downscale
from app.rgbd.tum import DepthRegistrationConfig, TumDatasetConfig, load_tum_sequence, register_depth

REPO = Path(__file__).resolve().parents[1]
SIZES = [(37, 53), (48, 64)]  # odd (the last row and column are dropped by the halving) and even
DEPTH_SCALE = 5000.0
REAL_PAIRS = [  # (rgb folder, depth folder) of real benchmark files
    ("tum_rgbd/rgbd_dataset_freiburg1_xyz/rgb", "tum_rgbd/rgbd_dataset_freiburg1_xyz/depth"),
    ("tum_rgbd/rgbd_dataset_freiburg2_desk/rgb", "tum_rgbd/rgbd_dataset_freiburg2_desk/depth"),
]
REAL_FILES_PER_FOLDER = 4


def _image(kind: str, shape: tuple[int, int], seed: int = 0) -> np.ndarray:
    """Smooth structure plus noise, distinct channels, zeros (invalid depth) and maxima."""
    h, w = shape
    rng = np.random.default_rng(seed)
    ramp = np.add.outer(np.arange(h), 3 * np.arange(w))
    if kind == "depth":
        img = (ramp * 300 + rng.integers(0, 2000, (h, w))).astype(np.uint16)
        img[rng.random((h, w)) < 0.15] = 0
        img[0, :5] = 65535
        img[1, 1:3] = 0  # a 2x2 block with only some valid depths
        img[2:4, 4:6] = 0  # and one with none
        return img
    channels = {"grey": 1, "bgr": 3, "bgra": 4}[kind]
    img = (ramp[:, :, None] * np.arange(1, channels + 1) + rng.integers(0, 40, (h, w, channels))) % 256
    img = img.astype(np.uint8)
    img[0, 0] = 255
    return img[:, :, 0] if channels == 1 else img


def _write(path: Path, img: np.ndarray, png_filter: int) -> Path:
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_FILTER, png_filter])
    return path


def _long_way_grey(path: Path) -> np.ndarray:
    """Decoded by OpenCV, BGR->grey by OpenCV, to float32 [0, 1], halved by the pyramid's kernel."""
    gray = tum._gray_of(path, cv2.imread(str(path), cv2.IMREAD_UNCHANGED))
    return downscale(gray, gray, np.eye(3), parallel=False)[0]


def _long_way_depth(path: Path, units_per_m: float = DEPTH_SCALE) -> np.ndarray:
    depth = cv2.imread(str(path), cv2.IMREAD_UNCHANGED).astype(np.float32) / np.float32(units_per_m)
    return downscale(depth, depth, np.eye(3), parallel=False)[1]


def test_grey_formula_is_opencvs_on_every_colour():
    v = np.arange(1 << 24, dtype=np.uint32)
    bgr = np.stack([(v >> 16) & 255, (v >> 8) & 255, v & 255], -1).astype(np.uint8).reshape(4096, 4096, 3)
    b, g, r = (bgr[..., k].astype(np.int64) for k in range(3))
    ours = (tum._GRAY_R15 * r + tum._GRAY_G15 * g + tum._GRAY_B15 * b + tum._GRAY_ROUND15) >> tum._GRAY_SHIFT
    np.testing.assert_array_equal(ours, cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))


@pytest.mark.parametrize("shape", SIZES)
@pytest.mark.parametrize("filter_name", sorted(FILTERS))
@pytest.mark.parametrize("kind", ["grey", "bgr", "bgra"])
def test_level_one_grey_of_every_filter_and_kind_is_the_long_way(tmp_path, kind, filter_name, shape):
    path = _write(tmp_path / "c.png", _image(kind, shape), FILTERS[filter_name])
    half = tum._png_decode_half(path, tum._HalfSize())
    assert half is not None and half.level == 1 and half.file_shape == shape
    expected = _long_way_grey(path)
    assert half.image.dtype == np.float32 and half.image.shape == (shape[0] // 2, shape[1] // 2)
    np.testing.assert_array_equal(half.image, expected)


@pytest.mark.parametrize("shape", SIZES)
@pytest.mark.parametrize("filter_name", sorted(FILTERS))
def test_level_one_depth_of_every_filter_is_the_long_way(tmp_path, filter_name, shape):
    path = _write(tmp_path / "d.png", _image("depth", shape), FILTERS[filter_name])
    half = tum._png_decode_half(path, tum._HalfSize(DEPTH_SCALE))
    assert half is not None and half.level == 1 and half.file_shape == shape
    expected = _long_way_depth(path)
    assert np.count_nonzero(expected == 0) > 0 and np.count_nonzero(expected) > 0.5 * expected.size
    np.testing.assert_array_equal(half.image, expected)


def test_halving_a_depth_alone_is_the_pyramids(tmp_path):
    depth = _image("depth", (37, 53)).astype(np.float32) / np.float32(1000.0)
    np.testing.assert_array_equal(tum._halve_depth(depth), downscale(depth, depth, np.eye(3), parallel=False)[1])


def _sorting_zbuffer(raw: np.ndarray, units_per_m: float, reg: DepthRegistrationConfig, K: np.ndarray,
                     shape: tuple[int, int]) -> np.ndarray:
    """The registration in numpy, the kernel's arithmetic written out (no matrix product, whose summation order
    could differ), nearest depth per pixel by sorting, then ``shift_px``."""
    H, W = shape
    v, u = np.nonzero(raw > 0)
    z = (raw[v, u].astype(np.float32) / np.float32(units_per_m)).astype(np.float64)
    X = (u - reg.depth_cx) / reg.depth_fx * z
    Y = (v - reg.depth_cy) / reg.depth_fy * z
    T = np.asarray(reg.T_c_d, dtype=float)
    q = [T[k, 0] * X + T[k, 1] * Y + T[k, 2] * z + T[k, 3] for k in range(3)]
    with np.errstate(divide="ignore", invalid="ignore"):
        uc = np.rint(K[0, 0] * q[0] / q[2] + K[0, 2])
        vc = np.rint(K[1, 1] * q[1] / q[2] + K[1, 2])
    ok = (q[2] > 1e-6) & (uc >= 0) & (uc < W) & (vc >= 0) & (vc < H)
    uc, vc, zc = uc[ok].astype(np.int64), vc[ok].astype(np.int64), q[2][ok].astype(np.float32)
    order = np.argsort(-zc, kind="stable")  # far first: nearer points overwrite
    out = np.zeros((H, W), dtype=np.float32)
    out[vc[order], uc[order]] = zc[order]
    return tum._shift_depth(out, reg.shift_px, shape)


def _turned_registration(shift_px: tuple[int, int]) -> DepthRegistrationConfig:
    """A depth camera turned 25 deg about y and 10 deg about x and moved: part of the image falls outside the
    colour image, the near rows (depth 0.15 m at the top) partly behind the colour camera."""
    a, b = np.deg2rad(25.0), np.deg2rad(10.0)
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    T = np.eye(4)
    T[:3, :3] = Ry @ Rx
    T[:3, 3] = (0.05, -0.2, -0.12)
    return DepthRegistrationConfig(mode="reproject", depth_fx=40.0, depth_fy=41.0, depth_cx=26.3, depth_cy=18.1,
                                   T_c_d=T.tolist(), shift_px=shift_px)


@pytest.mark.parametrize("shift_px", [(0, 0), (-3, 2)])
@pytest.mark.parametrize("filter_name", sorted(FILTERS))
def test_registration_straight_from_the_rows_is_the_long_way(tmp_path, filter_name, shift_px):
    shape = (37, 53)
    raw = _image("depth", shape)
    raw[:4] = np.where(raw[:4] > 0, 150, 0)  # 0.15 m at 1000 units per metre: near points
    path = _write(tmp_path / "d.png", raw, FILTERS[filter_name])
    reg = _turned_registration(shift_px)
    K = np.array([[45.0, 0.0, 27.0], [0.0, 44.0, 17.5], [0.0, 0.0, 1.0]])
    out_shape = (31, 47)  # another size than the depth image's
    done = tum._png_decode_reprojected(path, tum._Reprojected(1000.0, reg, K, out_shape))
    assert done is not None and done.level == 0 and done.file_shape == shape
    long_way = register_depth(cv2.imread(str(path), cv2.IMREAD_UNCHANGED), reg, K, out_shape, 1000.0)
    np.testing.assert_array_equal(done.image, long_way)
    reference = _sorting_zbuffer(raw, 1000.0, reg, K, out_shape)
    assert 0.2 * reference.size < np.count_nonzero(reference) < 0.9 * reference.size  # some fall outside
    np.testing.assert_array_equal(done.image, reference)


def test_what_the_fused_decoders_do_not_read_goes_the_old_way(tmp_path):
    img = _image("bgr", (37, 53))
    gamma = _write(tmp_path / "gamma.png", img, cv2.IMWRITE_PNG_FILTER_SUB)
    data = gamma.read_bytes()
    body = (45455).to_bytes(4, "big")
    chunk = len(body).to_bytes(4, "big") + b"gAMA" + body + zlib.crc32(b"gAMA" + body).to_bytes(4, "big")
    gamma.write_bytes(data[:33] + chunk + data[33:])  # a chunk that could change the values: OpenCV decodes it
    assert tum._png_decode_half(gamma, tum._HalfSize()) is None
    decoded, refusal = tum._decode(gamma, tum._HalfSize())
    assert refusal is None and isinstance(decoded, np.ndarray)
    np.testing.assert_array_equal(decoded, cv2.imread(str(gamma), cv2.IMREAD_UNCHANGED))
    # an 8-bit image asked for as depth, a 16-bit one as grey: decoded unchanged (the reader's checks refuse them)
    grey8 = _write(tmp_path / "grey8.png", _image("grey", (37, 53)), cv2.IMWRITE_PNG_FILTER_SUB)
    depth16 = _write(tmp_path / "depth16.png", _image("depth", (37, 53)), cv2.IMWRITE_PNG_FILTER_SUB)
    assert tum._png_decode_half(grey8, tum._HalfSize(DEPTH_SCALE)) is None
    assert tum._png_decode_half(depth16, tum._HalfSize()) is None
    assert tum._decode(depth16, tum._HalfSize())[0].dtype == np.uint16
    assert tum._png_decode_reprojected(grey8, tum._Reprojected(1000.0, _turned_registration((0, 0)), np.eye(3),
                                                                (5, 5))) is None
    # a JPEG asked for at level 1 without the reduced decode: decoded unchanged
    jpg = tmp_path / "c.jpg"
    assert cv2.imwrite(str(jpg), img)
    assert tum._decode(jpg, tum._HalfSize())[0].shape == img.shape


def _sequence(root: Path, depth_image: np.ndarray | None = None, colour: np.ndarray | None = None):
    """A 3-frame TUM-layout folder of PNGs (48x64)."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(3):
        c = _image("bgr", (48, 64), seed=i) if colour is None else colour
        d = _image("depth", (48, 64), seed=i) if depth_image is None else depth_image
        _write(root / "rgb" / f"{i}.png", c, cv2.IMWRITE_PNG_ALL_FILTERS)
        _write(root / "depth" / f"{i}.png", d, cv2.IMWRITE_PNG_ALL_FILTERS)
    (root / "rgb.txt").write_text("".join(f"{0.1 * i:.1f} rgb/{i}.png\n" for i in range(3)))
    (root / "depth.txt").write_text("".join(f"{0.1 * i:.1f} depth/{i}.png\n" for i in range(3)))
    cfg = TumDatasetConfig(path=root.name, camera="custom", fx=50.0, fy=50.0, cx=31.5, cy=23.5,
                           depth_scale=DEPTH_SCALE, groundtruth=None)
    return load_tum_sequence(cfg, root.parent)


def _long_way_frame(seq, i: int, level: int) -> tuple[np.ndarray, np.ndarray]:
    gray, depth = tum.read_gray(seq.rgb_paths[i]), seq.read_depth(i)
    for _ in range(level):
        gray, depth, _ = downscale(gray, depth, np.eye(3), parallel=False)
    return gray, depth


@pytest.mark.parametrize("level", [1, 2, 3])
def test_read_frame_at_level_is_the_long_way(tmp_path, level):
    seq = _sequence(tmp_path / "seq")
    for i in range(len(seq)):
        _, gray, depth = seq.read_frame_at_level(i, level)
        g, d = _long_way_frame(seq, i, level)
        np.testing.assert_array_equal(gray, g)
        np.testing.assert_array_equal(depth, d)


def test_a_depth_image_of_another_size_is_a_data_error_naming_it(tmp_path):
    seq = _sequence(tmp_path / "seq", depth_image=_image("depth", (40, 64)))
    with pytest.raises(DataError) as err:
        seq.read_frame_at_level(0, 1)
    assert str(seq.depth_paths[0]) in str(err.value) and "64x40" in str(err.value)


def test_a_colour_image_of_another_size_is_a_data_error_naming_it(tmp_path):
    seq = _sequence(tmp_path / "seq")
    _write(seq.rgb_paths[1], _image("bgr", (48, 62)), cv2.IMWRITE_PNG_FILTER_SUB)
    with pytest.raises(DataError) as err:
        seq.read_frame_at_level(1, 1)
    assert str(seq.rgb_paths[1]) in str(err.value) and "62x48" in str(err.value)


def test_an_8bit_depth_image_is_a_data_error_naming_it(tmp_path):
    seq = _sequence(tmp_path / "seq")
    _write(seq.depth_paths[2], _image("grey", (48, 64)), cv2.IMWRITE_PNG_FILTER_SUB)
    with pytest.raises(DataError) as err:
        seq.read_frame_at_level(2, 1)
    assert str(seq.depth_paths[2]) in str(err.value) and "uint16" in str(err.value)


def test_a_16bit_colour_image_is_a_data_error_naming_it(tmp_path):
    seq = _sequence(tmp_path / "seq")
    _write(seq.rgb_paths[0], _image("depth", (48, 64)), cv2.IMWRITE_PNG_FILTER_SUB)
    with pytest.raises(DataError) as err:
        seq.read_frame_at_level(0, 1)
    assert str(seq.rgb_paths[0]) in str(err.value) and "8-bit" in str(err.value)


@pytest.mark.parametrize("rgb_folder, depth_folder", REAL_PAIRS)
def test_real_tum_files_at_level_one_are_the_long_way(rgb_folder, depth_folder):
    root = data_root_path()
    require_data(root / rgb_folder, "TUM RGB-D benchmark files")
    for folder, request, long_way in ((rgb_folder, tum._HalfSize(), _long_way_grey),
                                      (depth_folder, tum._HalfSize(DEPTH_SCALE), _long_way_depth)):
        files = sorted((root / folder).glob("*.png"))
        assert files
        for path in files[:: max(1, len(files) // REAL_FILES_PER_FOLDER)][:REAL_FILES_PER_FOLDER]:
            half = tum._png_decode_half(path, request)
            assert half is not None, path
            np.testing.assert_array_equal(half.image, long_way(path))


@pytest.fixture(scope="module")
def redkitchen():
    require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen (TUM layout)")
    ds = load_config(REPO / "configs" / "rgbd_7scenes_redkitchen.yaml", []).dataset
    return ds, load_tum_sequence(ds, data_root_path())


def test_real_7scenes_depth_registered_from_the_rows_is_the_long_way(redkitchen):
    ds, seq = redkitchen
    assert ds.registration.mode == "reproject"
    request = tum._Reprojected(ds.depth_scale, ds.registration, seq.K, seq.shape)
    for i in (0, 61, 150, 299):
        done = tum._png_decode_reprojected(seq.depth_paths[i], request)
        assert done is not None
        np.testing.assert_array_equal(done.image, seq.read_depth(i))


@pytest.mark.parametrize("level", [1, 2])
def test_real_7scenes_frames_at_a_level_are_the_long_way(redkitchen, level):
    _ds, seq = redkitchen
    for i in (3, 177):
        _, gray, depth = seq.read_frame_at_level(i, level)
        d = seq.read_depth(i)
        for _ in range(level):
            d = downscale(d, d, np.eye(3), parallel=False)[1]
        np.testing.assert_array_equal(depth, d)
        np.testing.assert_array_equal(gray, tum.read_gray_reduced_jpeg(seq.rgb_paths[i], level, seq.shape))


def test_a_registration_into_2_31_pixels_or_more_is_refused_before_allocating():
    reg = _turned_registration((0, 0))
    with pytest.raises(ValueError, match="too large"):  # its int32 pixel index would overflow
        register_depth(np.ones((2, 2), dtype=np.uint16), reg, np.eye(3), (1 << 16, 1 << 15), 1000.0)
