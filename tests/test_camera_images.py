"""Camera images are encoded exactly as trifinger_rl_datasets' image loader decodes them."""

from __future__ import annotations

import numpy as np
import pytest
from trifinger_rl_datasets.dataset_env import ImageLoader

from trifinger_cluster.datasets import camera_images as ci


def smooth_frame(seed: int = 0) -> np.ndarray:
    """A (3, 270, 270, 3) uint8 frame of smooth random colour gradients."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0 : ci.IMAGE_SHAPE[0], 0 : ci.IMAGE_SHAPE[1]] / ci.IMAGE_SHAPE[0]
    frame = np.empty((ci.N_CAMERAS, *ci.IMAGE_SHAPE, ci.N_CHANNELS), dtype=np.uint8)
    for camera in range(ci.N_CAMERAS):
        for channel in range(ci.N_CHANNELS):
            fx, fy, phase = rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0), rng.uniform(0, 6)
            wave = np.sin(fx * 2 * np.pi * x + phase) * np.cos(fy * 2 * np.pi * y)
            frame[camera, :, :, channel] = np.round(127.5 + 100 * wave).astype(np.uint8)
    return frame


def load_with_real_loader(encoded: list[bytes]) -> np.ndarray:
    """The images decoded by the loader's own thread, as get_image_data runs it."""
    image_data = np.empty(len(encoded), dtype=object)
    image_data[:] = encoded
    out = np.zeros((1, ci.N_CAMERAS, ci.N_CHANNELS, *ci.IMAGE_SHAPE), dtype=np.uint8)
    loader = ImageLoader(
        loader_id=0,
        n_loaders=1,
        image_data=image_data,
        unique_images=out,
        n_unique_images=len(encoded),
        n_cameras=ci.N_CAMERAS,
        reorder_pixels=ci.REORDER_PIXELS,
        timestep_dimension=True,
    )
    loader.run()
    return out[0]


def test_the_real_loader_decodes_what_decode_image_decodes() -> None:
    encoded = ci.encode_frame(smooth_frame())
    assert len(encoded) == ci.N_CAMERAS
    by_loader = load_with_real_loader(encoded)
    ours = np.stack([ci.decode_image(image) for image in encoded])
    assert ours.shape == (ci.N_CAMERAS, ci.N_CHANNELS, *ci.IMAGE_SHAPE)
    np.testing.assert_array_equal(by_loader, ours)


def test_a_smooth_image_comes_back_close_to_the_rendered_one() -> None:
    frame = smooth_frame(seed=1)
    decoded = load_with_real_loader(ci.encode_frame(frame))
    rendered = np.transpose(frame, (0, 3, 1, 2)).astype(np.int16)
    # the border rows/columns lack neighbours for the interpolation
    error = np.abs(decoded.astype(np.int16) - rendered)[..., 2:-2, 2:-2]
    assert error.max() <= 12
    assert error.mean() < 2.0


@pytest.mark.parametrize("colour", [0, 2], ids=["red", "blue"])
def test_red_and_blue_are_not_swapped(colour: int) -> None:
    frame = np.zeros((ci.N_CAMERAS, *ci.IMAGE_SHAPE, ci.N_CHANNELS), dtype=np.uint8)
    frame[..., colour] = 200
    decoded = load_with_real_loader(ci.encode_frame(frame))
    expected = np.zeros_like(decoded)
    expected[:, colour] = 200
    np.testing.assert_array_equal(decoded, expected)


def test_the_reorder_is_the_exact_inverse_of_the_loaders() -> None:
    rng = np.random.default_rng(2)
    mosaic = rng.integers(0, 256, size=ci.IMAGE_SHAPE, dtype=np.uint8)
    loader = ImageLoader(0, 1, None, None, 0, ci.N_CAMERAS, True, True)
    # blocks the loader's un-reorder turns into this mosaic: ours is its inverse
    rgb_carrying_mosaic = np.repeat(mosaic[:, :, None], 3, axis=2)
    blocks = ci.bayer_blocks(rgb_carrying_mosaic)
    np.testing.assert_array_equal(loader._reorder_pixels(blocks), mosaic)
    np.testing.assert_array_equal(ci.mosaic_of_blocks(blocks), mosaic)
    random_blocks = rng.integers(0, 256, size=ci.IMAGE_SHAPE, dtype=np.uint8)
    np.testing.assert_array_equal(
        ci.mosaic_of_blocks(random_blocks), loader._reorder_pixels(random_blocks)
    )


def test_encoding_is_lossless_on_the_sampled_pixels() -> None:
    frame = smooth_frame(seed=3)
    for camera, image in enumerate(ci.encode_frame(frame)):
        decoded = ci.decode_image(image)
        rgb = frame[camera]
        # where the mosaic sampled a colour, the demosaic keeps it (OpenCV re-interpolates
        # the outermost row and column)
        inner = (slice(1, -1), slice(1, -1))
        np.testing.assert_array_equal(decoded[0, 0::2, 0::2][inner], rgb[0::2, 0::2, 0][inner])
        np.testing.assert_array_equal(decoded[2, 1::2, 1::2][inner], rgb[1::2, 1::2, 2][inner])


def test_a_frame_of_the_wrong_shape_is_refused() -> None:
    with pytest.raises(ValueError, match="frame"):
        ci.encode_frame(np.zeros((2, 270, 270, 3), dtype=np.uint8))
    with pytest.raises(ValueError, match="even"):
        ci.encode_image(np.zeros((271, 270, 3), dtype=np.uint8))


def test_image_attrs_are_what_the_loader_reads() -> None:
    attrs = ci.image_attrs()
    assert attrs == {
        "n_cameras": 3,
        "n_channels": 3,
        "image_shape": [270, 270],
        "reorder_pixels": True,
        "compression": "image",
        "image_codec": "png",
    }
