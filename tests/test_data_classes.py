"""data.classes: classification data for the encoder pre-training (photos as panoramas, room-size classes, image
folders)."""

import math

import numpy as np
import pytest

from darswin_jax import data
from darswin_jax.data.classes import ImageFolderClasses, photo_panorama, room_size_class


def test_photo_panorama_puts_the_photo_in_front_and_black_elsewhere():
    photo = np.zeros((20, 40, 3), np.uint8)
    photo[:, :20] = (255, 0, 0)  # left half red
    photo[:, 20:] = (0, 0, 255)  # right half blue
    pano = photo_panorama(photo, fov_deg=90.0, height=64)
    h, w = pano.shape[:2]
    lon = np.pi * (2 * (np.arange(w) + 0.5) / w - 1)  # atan2(x, −z): 0 straight ahead, > 0 to the right
    row = h // 2  # the horizon
    right = np.flatnonzero((lon > np.radians(5)) & (lon < np.radians(40)))
    left = np.flatnonzero((lon < -np.radians(5)) & (lon > -np.radians(40)))
    outside = np.flatnonzero(np.abs(lon) > np.radians(50))
    assert (pano[row, right] == (0, 0, 255)).all() and (pano[row, left] == (255, 0, 0)).all()
    assert (pano[row, outside] == 0).all() and (pano[:4] == 0).all()  # behind, and straight up
    # Vertical extent: the photo is 20 px high at f = 20 px, so it reaches atan(10/20) = 26.6° above the horizon.
    polar = np.pi * (np.arange(h) + 0.5) / h
    elev = np.degrees(np.pi / 2 - polar)
    col = np.argmin(np.abs(lon - np.radians(10)))
    lit = elev[pano[:, col].any(-1)]
    assert abs(lit.max() - math.degrees(math.atan(10 / (20 / math.cos(np.radians(10)))))) < 3.0
    with pytest.raises(ValueError, match="photo_fov_deg"):
        photo_panorama(photo, fov_deg=180.0)


def test_room_size_class_bins_log_area():
    assert room_size_class((0, 0, 0), (2.5, 3, 2.5), 8) == 0
    assert room_size_class((0, 0, 0), (12, 3, 12), 8) == 7
    # The middle of log area (area = 30 m²) is the edge between bins 3 and 4 of 8.
    mid = math.sqrt(6.25 * 144)
    assert room_size_class((0, 0, 0), (math.sqrt(mid) * 1.01, 3, math.sqrt(mid)), 8) == 4
    assert room_size_class((0, 0, 0), (math.sqrt(mid) * 0.99, 3, math.sqrt(mid)), 8) == 3


def test_image_folder_classes_labels_splits_and_errors(tmp_path, image_folder):
    src = ImageFolderClasses(image_folder(tmp_path / "ds"))
    assert src.class_names == ["cat", "dog"] and src.num_classes == 2 and len(src) == 12
    assert list(src.labels) == [0] * 6 + [1] * 6
    assert all(n.startswith(("cat/", "dog/")) for n in src.names)
    train, test = src.split_indices("train"), src.split_indices("test")
    assert len(test) == 2 and sorted([*train, *test]) == list(range(12))
    rgb, depth = src.load(7)
    assert rgb.shape == (256, 512, 3) and rgb.dtype == np.uint8 and not depth.any()
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ImageFolderClasses(tmp_path / "nowhere")
    (tmp_path / "one" / "a").mkdir(parents=True)
    with pytest.raises(ValueError, match="one subfolder per class"):
        ImageFolderClasses(tmp_path / "one")
    (tmp_path / "one" / "b").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        ImageFolderClasses(tmp_path / "one")


def test_loader_batches_carry_the_labels_of_their_images(tmp_path, image_folder):
    src = ImageFolderClasses(image_folder(tmp_path / "ds"))
    loader = data.Loader(src, split="train", batch_size=5, xi_range=(0.5, 0.7), render_size=64, random_yaw=False)
    order = loader.epoch_order(0)
    batch = next(iter(loader))
    loader.close()
    assert batch["label"].dtype == np.int32
    assert list(batch["label"]) == [src.labels[i] for i in order[:5]]
    assert batch["image"].shape == (5, 64, 64, 3) and not batch["mask"].any()
