"""The ``aliked`` keypoint layer: the served ONNX graph + numpy detection and descriptor head give the
keypoints and descriptors of the authors' computation (``model_export.aliked``, in torch), and the
committed artifacts are what the export makes."""
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from model_export import ARTIFACTS  # noqa: E402
from model_export import aliked as reference  # noqa: E402
from pipeline import aliked  # noqa: E402
from pipeline.sparse import KEYPOINT_KINDS, extract  # noqa: E402
from pipeline.camera import Intrinsics  # noqa: E402


@pytest.fixture(scope="module")
def net():
    torch.manual_seed(0)
    return reference.pretrained()


def generated_image(seed: int = 3) -> np.ndarray:
    from scenegen.scene import generate_scene

    return generate_scene(seed, n_frames=2).frames[1].rgb


def real_image() -> np.ndarray:
    import cv2

    from tests.conftest import SHARED_DATA, need_shared

    path = need_shared(SHARED_DATA / "7scenes_redkitchen") / "frame-000400.color.jpg"
    return cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)


@pytest.mark.parametrize("image", [generated_image, real_image], ids=["generated", "kitchen"])
def test_served_keypoints_are_the_authors(net, image):
    rgb = image()
    with torch.inference_mode():
        xy_ref, desc_ref = (t.numpy() for t in net(torch.tensor(rgb).permute(2, 0, 1)[None].float() / 255))
    kp, _ = extract(rgb, Intrinsics(500, 500, 319.5, 239.5), "aliked")
    assert len(xy_ref) > 100 and len(kp.xy) == len(xy_ref)
    assert np.abs(kp.xy - xy_ref).max() < 1e-3                     # the same keypoints, in the same order
    assert kp.desc.dtype == np.uint8 and kp.desc.shape == (len(xy_ref), KEYPOINT_KINDS["aliked"])
    desc = kp.desc.astype(np.float32) / 127.5 - 1
    assert np.abs(desc - desc_ref).max() <= 0.5 / 127.5 + 1e-4      # the authors' descriptors, quantized
    # and at the same keypoints the head in numpy is the authors' to float32 precision
    m = aliked._loaded()
    image_in = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], np.float32) / 255
    _, *branches = m["session"].run(None, {"image": image_in})
    exact = aliked.describe(xy_ref.astype(np.float64), [b[0] for b in branches], m)
    assert np.abs(exact - desc_ref).max() < 1e-4


def test_a_flat_score_map_has_no_keypoints(monkeypatch):
    """Nothing stands out (every score below the threshold and at the mean): no keypoints, and an empty descriptor array of the
    layer's width, which the store and the matchers take."""
    assert aliked.detect(np.full((480, 640), 0.1, np.float32)).shape == (0, 2)
    monkeypatch.setattr(aliked, "detect", lambda scores: np.zeros((0, 2)))
    kp, _ = extract(np.full((480, 640, 3), 128, np.uint8), Intrinsics(500, 500, 319.5, 239.5), "aliked")
    assert kp.xy.shape == (0, 2) and kp.desc.shape == (0, KEYPOINT_KINDS["aliked"])


def test_detection_keeps_the_best_scores_when_too_many():
    rng = np.random.default_rng(0)
    scores = rng.uniform(0.3, 1.0, (480, 640)).astype(np.float32)
    with torch.inference_mode():
        ref = reference.detect(torch.from_numpy(scores), max_keypoints=500).numpy()
    ours = aliked.detect(scores, max_keypoints=500)
    assert len(ours) == len(ref) == 500
    assert np.abs(ours - ref).max() < 1e-3


def test_the_committed_artifacts_are_what_the_export_makes(tmp_path):
    reference.export(tmp_path)
    import onnxruntime as ort

    image = np.random.default_rng(1).uniform(0, 1, (1, 3, 480, 640)).astype(np.float32)
    ours = ort.InferenceSession(str(ARTIFACTS / aliked.ONNX_FILE)).run(None, {"image": image})
    made = ort.InferenceSession(str(tmp_path / aliked.ONNX_FILE)).run(None, {"image": image})
    for a, b in zip(ours, made):
        assert a.shape == b.shape and np.abs(a - b).max() < 1e-5
    committed, exported = np.load(ARTIFACTS / aliked.HEAD_FILE), np.load(tmp_path / aliked.HEAD_FILE)
    assert sorted(committed.files) == sorted(exported.files)
    for name in committed.files:
        np.testing.assert_array_equal(committed[name], exported[name])


def test_the_head_in_two_halves_is_the_head_on_one_thread():
    """From ``HEAD_SPLIT_FROM`` keypoints the descriptor head runs in two halves at once; each keypoint's
    descriptor comes from its own pixels, so the halves give the one-thread descriptors (to float32
    rounding: BLAS sums a half's rows in another order), in the keypoints' order."""
    m = aliked._loaded()
    rgb = generated_image()
    image = np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], np.float32) / 255
    _, *branches = m["session"].run(None, {"image": image})
    branches = [b[0] for b in branches]
    rng = np.random.default_rng(0)
    xy = rng.uniform([0, 0], [639, 479], (aliked.HEAD_SPLIT_FROM + 301, 2))
    levels = aliked.head_levels(branches)
    split = aliked.describe(xy, branches, m)
    one = aliked._describe(xy, levels, m)
    assert split.shape == (len(xy), KEYPOINT_KINDS["aliked"])
    np.testing.assert_allclose(split, one, atol=2e-6)
    np.testing.assert_array_equal(aliked.describe(xy[:100], branches, m), aliked._describe(xy[:100], levels, m))
