"""Classical detector: finds the marker with sub-pixel corners, refuses scenes without it."""
import numpy as np
import pytest

from markerdepth.detect import DetectorConfig, TemplateDetector
from markerdepth.errors import ImageReadError, TrainingError

from helpers import camera, default_template, random_pose, warp_scene


@pytest.fixture(scope="module")
def detector():
    return TemplateDetector(default_template())


def test_finds_marker_with_subpixel_corners(detector):
    rng = np.random.default_rng(3)
    K = camera()
    errs = []
    for i in range(8):
        R, t = random_pose(rng)
        img, truth = warp_scene(default_template(), R, t, K, seed=i)
        det = detector.detect(img)
        assert det.found, det.reason
        assert 0.0 < det.score <= 1.0
        errs.append(np.sqrt(((det.corners - truth) ** 2).sum(1).mean()))
    assert np.median(errs) < 0.6, errs


def test_no_marker_no_detection(detector):
    rng = np.random.default_rng(5)
    for i in range(5):
        # a scene with a different picture (the template flipped and shuffled in blocks)
        other = default_template()[::-1, ::-1].copy()
        blocks = other.reshape(6, 60, 8, 60, 3).transpose(0, 2, 1, 3, 4).reshape(48, 60, 60, 3)
        blocks = blocks[rng.permutation(48)].reshape(6, 8, 60, 60, 3).transpose(0, 2, 1, 3, 4).reshape(360, 480, 3)
        R, t = random_pose(rng)
        img, _ = warp_scene(np.ascontiguousarray(blocks), R, t, camera(), seed=i)
        det = detector.detect(img)
        assert not det.found and det.corners is None and det.reason


def test_textureless_template_is_refused():
    with pytest.raises(TrainingError, match="too little texture"):
        TemplateDetector(np.full((200, 300), 128, np.uint8))


@pytest.mark.parametrize("img", [np.zeros((0, 0), np.uint8), np.zeros((1, 1), np.uint8)])
def test_tiny_or_empty_images_raise(detector, img):
    with pytest.raises(ImageReadError):
        detector.detect(img)


def test_grey_rgba_and_16bit_frames(detector):
    rng = np.random.default_rng(7)
    R, t = random_pose(rng, 0.8, 1.2)
    img, truth = warp_scene(default_template(), R, t, camera(), seed=1)
    import cv2

    variants = [cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), cv2.cvtColor(img, cv2.COLOR_BGR2BGRA),
                img.astype(np.uint16) * 257]
    for v in variants:
        det = detector.detect(v)
        assert det.found
        assert np.abs(det.corners - truth).max() < 2.0


def test_roi_search_returns_full_frame_corners(detector):
    rng = np.random.default_rng(11)
    R, t = random_pose(rng, 1.0, 1.5)
    img, truth = warp_scene(default_template(), R, t, camera(), seed=2)
    lo, hi = truth.min(0) - 30, truth.max(0) + 30
    det = detector.detect(img, roi=(*lo, *hi))
    assert det.found
    assert np.abs(det.corners - truth).max() < 2.0


def test_config_round_trip_and_strict_keys():
    from markerdepth.errors import InputError

    cfg = DetectorConfig(ratio=0.7)
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(InputError, match="unknown setting 'rato'; did you mean 'ratio'"):
        DetectorConfig.from_dict({"rato": 0.7})
    with pytest.raises(InputError, match="ratio: '0.7' is not a number"):
        DetectorConfig.from_dict({"ratio": "0.7"})


def test_large_frames_are_searched_downscaled_and_refined(detector):

    rng = np.random.default_rng(13)
    R, t = random_pose(rng, 0.8, 1.6, 30)
    K = camera(62, (2560, 1920))
    img, truth = warp_scene(default_template(), R, t, K, size=(2560, 1920), seed=4)
    det = detector.detect(img)
    assert det.found and det.downscaled == 0.5
    side = np.linalg.norm(truth[1] - truth[0])
    assert np.sqrt(((det.corners - truth) ** 2).sum(1).mean()) < 0.005 * side  # of a ~530 px wide marker


def test_huge_image_files_are_refused_before_decoding(tmp_path):
    import cv2

    from markerdepth.formats.imageio import read_image

    p = tmp_path / "huge.png"
    ok, buf = cv2.imencode(".png", np.zeros((16, 16), np.uint8))
    b = bytearray(buf.tobytes())
    b[16:20] = (20000).to_bytes(4, "big")  # claim 20000 x 20000 in the header
    b[20:24] = (20000).to_bytes(4, "big")
    p.write_bytes(bytes(b))
    with pytest.raises(ImageReadError, match="above the 100 MP limit"):
        read_image(p)


def test_dark_and_saturated_frames_give_a_clear_result(detector):
    rng = np.random.default_rng(17)
    R, t = random_pose(rng, 0.8, 1.5, 20)
    img, _ = warp_scene(default_template(), R, t, camera(), seed=6)
    dark = (img * 0.25).astype(np.uint8)
    assert detector.detect(dark).found  # SIFT and ECC are contrast invariant
    black = np.zeros_like(img)
    white = np.full_like(img, 255)
    for frame in (black, white):
        det = detector.detect(frame)
        assert not det.found and det.reason


def test_detection_is_repeatable_across_instances():
    """Same frame, same template -> identical corners, whatever ran before in the process."""
    import cv2

    rng = np.random.default_rng(19)
    R, t = random_pose(rng, 1.5, 3.0, 40)
    img, _ = warp_scene(default_template(), R, t, camera(), seed=8)
    out = []
    for seed in (1, 99):
        cv2.setRNGSeed(seed)
        det = TemplateDetector(default_template()).detect(img)
        out.append(None if det.corners is None else det.corners.copy())
    assert out[0] is not None and np.array_equal(out[0], out[1])
