"""Undoing the client's image resize: openpi's letterbox (`pad`) and RoboArena's stretch (`squash`)."""

import numpy as np
import pytest
import torch
from openpi_client import image_tools
from PIL import Image

from duetwm.data.video import resize_frames
from duetwm.plan.config import PlanConfig
from duetwm.serve.config import ServeConfig
from duetwm.serve.images import ClientResizeError, pad_box, prepare_image
from duetwm.serve.policy import Goal, Policy

CAMERA = (180, 320)  # a 16:9 camera frame (DROID's ZED: 720 x 1280)
S = 32  # the encoder's input side


def _camera_frame() -> np.ndarray:
    """Smooth structure that survives resizing (gradients and a few blocks), 16:9, never black."""
    h, w = CAMERA
    y, x = np.mgrid[0:h, 0:w]
    frame = np.stack([40 + 200 * x / w, 40 + 200 * y / h, 40 + 100 * (np.sin(x / 25.0) * np.cos(y / 19.0) + 1)], -1)
    frame[40:90, 30:80] = (250, 60, 60)  # a block on the left (cropped away by `crop` models)
    frame[100:150, 150:200] = (60, 250, 60)  # a block in the middle
    return frame.astype(np.uint8)


def _roboarena_squash(frame: np.ndarray) -> np.ndarray:
    """RoboArena's evaluation client: stretch to the server's resolution (PIL, Lanczos), aspect ignored."""
    return np.array(Image.fromarray(frame).resize((224, 224), resample=Image.LANCZOS))


def _encoder_view(image: np.ndarray) -> np.ndarray:
    """What the encoder does with whatever it gets: squash to S x S."""
    return resize_frames(image[None], S, channels="last")[0].numpy().astype(np.float64)


def _training_view(frame: np.ndarray, data_resize: str) -> np.ndarray:
    return resize_frames(frame[None], S, channels="last", mode=data_resize)[0].numpy().astype(np.float64)


CLIENTS = {"pad": lambda f: image_tools.resize_with_pad(f, 224, 224), "squash": _roboarena_squash}


@pytest.mark.parametrize("data_resize", ["squash", "crop"])
@pytest.mark.parametrize("client_resize", ["pad", "squash"])
def test_prepared_client_images_match_the_training_frames(client_resize, data_resize):
    frame = _camera_frame()
    sent = CLIENTS[client_resize](frame)
    assert sent.shape == (224, 224, 3)
    want = _training_view(frame, data_resize)
    got = _encoder_view(prepare_image(sent, client_resize, data_resize, CAMERA))
    as_is = _encoder_view(sent)  # the image without undoing the client's resize
    err, err_as_is = np.abs(got - want).mean(), np.abs(as_is - want).mean()
    assert err < 1.0, f"{client_resize}/{data_resize}: mean error {err:.2f}"
    if (client_resize, data_resize) != ("squash", "squash"):  # the one pairing that needs no undoing
        assert err_as_is > 4 * err + 5, (err, err_as_is)


def test_pad_box_is_the_letterbox_of_openpi_client():
    sent = image_tools.resize_with_pad(_camera_frame(), 224, 224)
    top, left, h, w = pad_box((224, 224), CAMERA)
    assert (top, left, h, w) == (49, 0, 126, 224)
    assert sent[:top].max() == 0 and sent[top + h :].max() == 0 and sent[top : top + h].min() > 0


def test_pad_mode_refuses_an_image_without_bands():
    with pytest.raises(ClientResizeError, match="--client-resize squash"):
        prepare_image(_roboarena_squash(_camera_frame()), "pad", "squash", CAMERA, key="observation/wrist_image_left")


class _RecordingModel:
    """Records the images the policy hands to the encoder (a WorldModel that is never planned with)."""

    views = ("side", "wrist")
    cost_normalization = "joint"
    needs_state = False

    def __init__(self):
        self.seen = []

    def encode(self, images, states=None):
        self.seen.append({v: tuple(x.shape) for v, x in images.items()})
        return {v: torch.zeros(images[v].shape[0], 4, 8) for v in self.views}

    def rollout(self, z0, s0, actions):  # pragma: no cover - not planned with here
        raise AssertionError("not used")


@pytest.mark.parametrize("client_resize,shape", [("pad", (126, 224)), ("squash", (224, 224))])
def test_policy_metadata_and_encoding_follow_the_settings(client_resize, shape):
    model = _RecordingModel()
    cfg = ServeConfig(client_resize=client_resize, camera_size=CAMERA)
    goal_file = _camera_frame()  # goal files are camera frames: taken as they are
    policy = Policy(model, PlanConfig(), cfg, goal=Goal({"side": goal_file, "wrist": goal_file}, client_resize="none"))
    meta = policy.metadata()
    assert meta["data"] == {"resize": "squash"} and meta["client_resize"] == client_resize
    sent = CLIENTS[client_resize](_camera_frame())
    policy.encode({"side": sent, "wrist": sent}, None)
    assert model.seen[0]["side"] == (1, 3, *CAMERA)  # the goal
    assert model.seen[1]["side"] == (1, 3, *shape)
