"""Per-frame image transforms, run after the shuffle: decode, resize, seeded augmentation, dropout.

Images stay uint8 end to end (the model scales to [-1, 1] on device). Every random op draws from its
own stateless seed split off the frame's seed, so one op's parameters never shift another's.
"""

from __future__ import annotations

import tensorflow as tf

from cast_jax.data.config import FrameConfig

Tensor = tf.Tensor


def decode_resize(encoded: Tensor, valid: Tensor, size: tuple[int, int]) -> Tensor:
    """[] encoded JPEG/PNG -> [h, w, 3] uint8 resized (bilinear); zeros when not `valid` (no decode)."""

    def decode():
        img = tf.io.decode_image(encoded, channels=3, expand_animations=False)
        img.set_shape([None, None, 3])
        same = tf.reduce_all(tf.equal(tf.shape(img)[:2], size))
        # Bilinear output stays within [0, 255]; +0.5 then a saturating cast rounds in one pass.
        resized = lambda: tf.saturate_cast(tf.image.resize(img, size) + 0.5, tf.uint8)
        return tf.cond(same, lambda: img, resized)

    out = tf.cond(valid, decode, lambda: tf.zeros([*size, 3], tf.uint8))
    out.set_shape([*size, 3])
    return out


def augment(image: Tensor, seed: Tensor, config: FrameConfig) -> Tensor:
    """[h, w, 3] uint8 -> same shape: random resized crop, then brightness/contrast/saturation/hue jitter."""
    h, w = config.image_size
    seeds = tf.random.experimental.stateless_split(seed, 5)
    box_begin, box_size, _ = tf.image.stateless_sample_distorted_bounding_box(
        tf.shape(image), bounding_boxes=tf.constant([[[0.0, 0.0, 1.0, 1.0]]]), seed=seeds[0],
        min_object_covered=0.0, aspect_ratio_range=config.crop_ratio, area_range=config.crop_scale,
        use_image_if_no_bounding_boxes=True,
    )
    crop = tf.slice(image, box_begin, box_size)
    x = tf.image.resize(crop, (h, w)) / 255.0
    if config.brightness:
        x = tf.image.stateless_random_brightness(x, config.brightness, seeds[1])
    if config.contrast:
        x = tf.image.stateless_random_contrast(x, 1 - config.contrast, 1 + config.contrast, seeds[2])
    if config.saturation:
        x = tf.image.stateless_random_saturation(x, 1 - config.saturation, 1 + config.saturation, seeds[3])
    if config.hue:
        x = tf.image.stateless_random_hue(x, config.hue, seeds[4])
    return tf.cast(tf.round(tf.clip_by_value(x, 0.0, 1.0) * 255.0), tf.uint8)


def history_dropout(image_mask: Tensor, rate: float, seed: Tensor) -> Tensor:
    """[W] mask -> mask with each past frame (not the last, current one) dropped with probability `rate`."""
    if rate <= 0:
        return image_mask
    keep = tf.random.stateless_uniform(tf.shape(image_mask), seed) >= rate
    is_current = tf.range(tf.shape(image_mask)[0]) == tf.shape(image_mask)[0] - 1
    return image_mask & (keep | is_current)


def frame_transform(frame: dict[str, Tensor], seed: Tensor, config: FrameConfig, train: bool) -> dict[str, Tensor]:
    """Decodes a frame record's [W] encoded window into image [W, h, w, 3] uint8 (+ updated image_mask)."""
    seeds = tf.random.experimental.stateless_split(seed, 2)
    mask = frame["image_mask"]
    if train:
        mask = history_dropout(mask, config.history_dropout, seeds[0])
    images = []
    for i in range(frame["image"].shape[0]):  # W is small and static
        img = decode_resize(frame["image"][i], mask[i], config.image_size)
        if train and config.augment:
            # One draw for the whole window: the crop and colours must not jitter from frame to frame.
            img = tf.cond(mask[i], lambda img=img: augment(img, seeds[1], config), lambda img=img: img)
        images.append(img)
    return {**frame, "image": tf.stack(images), "image_mask": mask}
