"""Domain randomisation of the training images, so that detectors trained on renders work on photographs.

Two places, each transform with its own probability (:class:`Randomisation`,
filled from the ``aug_*`` fields of :class:`~posekit.training.config.TrainConfig`):

* per pasted object, before it is pasted (:meth:`Randomiser.crop`): random
  lighting of the rendered crop (a brightness gradient or a highlight across it,
  the colour temperature of the light) and a colour change of its material;
  its edges may be defocused when pasted and distractor crops may be pasted over
  it as occluders (both done by :func:`~posekit.training.cutpaste.compose`, driven
  by :meth:`Randomiser.edge_sigma` and :meth:`Randomiser.occluder_count`);
* on the composed image (:meth:`Randomiser.image`), in the order a camera applies
  them: exposure (brightness, contrast, gamma), colour (hue, saturation), optics
  (Gaussian or motion blur), sensor noise, JPEG compression.

The transforms are albumentations' (MIT). Every call is seeded from the caller's
generator, so the same seed gives the same images.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["Randomisation", "Randomiser"]

# albumentations asks PyPI for a newer version at import unless told not to; nothing here goes online.
os.environ.setdefault("NO_ALBUMENTATIONS_UPDATE", "1")


@dataclass(frozen=True)
class Randomisation:
    """The probability of each randomisation (0 switches it off).

    Attributes:
        light: per object: random lighting of the crop (gradient or highlight, colour temperature).
        material: per object: brightness, contrast and hue of the crop.
        edges: per object: its pasted edges blended over 0.5-1.5 px (defocus).
        occluders: per object: 1-2 distractor crops pasted over part of it (unlabelled).
        exposure: image: brightness, contrast and gamma.
        hsv: image: hue, saturation and value shift.
        blur: image: Gaussian blur (sigma 0.3-1.2 px).
        motion_blur: image: linear motion blur of 3-7 px.
        noise: image: sensor noise (Gaussian, ISO colour noise or shot noise).
        jpeg: image: JPEG compression at quality 40-95.
        white_balance: image: the camera's colour balance, a colour temperature of 3500-8000 K
            and a gain of 0.8-1.2 on each channel (a gray object takes the tint the camera gives it).
    """

    light: float = 0.0
    material: float = 0.0
    edges: float = 0.0
    occluders: float = 0.0
    exposure: float = 0.0
    hsv: float = 0.0
    blur: float = 0.0
    motion_blur: float = 0.0
    noise: float = 0.0
    jpeg: float = 0.0
    white_balance: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            p = getattr(self, f.name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"randomisation {f.name}={p!r} is not a probability in [0, 1]")

    @classmethod
    def from_config(cls, config: Any) -> Randomisation:
        """The ``aug_<name>`` fields of a TrainConfig."""
        return cls(**{f.name: float(getattr(config, f"aug_{f.name}")) for f in fields(cls)})

    @property
    def per_object(self) -> bool:
        """Whether any per-object randomisation is on."""
        return max(self.light, self.material, self.edges, self.occluders) > 0

    @property
    def per_image(self) -> bool:
        """Whether any randomisation of the composed image is on."""
        return max(self.exposure, self.hsv, self.blur, self.motion_blur, self.noise, self.jpeg, self.white_balance) > 0


class Randomiser:
    """The transforms of a :class:`Randomisation`, built once, applied with per-call seeds.

    Args:
        r: the probabilities.
    """

    def __init__(self, r: Randomisation) -> None:
        import albumentations as A

        self.r = r
        self._crop = A.Compose([
            A.Illumination(mode="linear", intensity_range=(0.05, 0.2), effect_type="both", p=r.light * 0.6),
            A.Illumination(mode="gaussian", intensity_range=(0.05, 0.2), effect_type="brighten",
                           sigma_range=(0.2, 0.5), p=r.light * 0.6),
            A.PlanckianJitter(mode="blackbody", temperature_limit=(3000, 9000), p=r.light),
            A.RandomBrightnessContrast(brightness_limit=(-0.25, 0.2), contrast_limit=(-0.25, 0.25), p=r.material),
            A.HueSaturationValue(hue_shift_limit=6, sat_shift_limit=25, val_shift_limit=0, p=r.material),
        ])
        # the colour balance only when it is on: transforms at p=0 would still draw, and change the others' images
        balance = [A.PlanckianJitter(mode="blackbody", temperature_limit=(3500, 8000), p=r.white_balance),
                   A.MultiplicativeNoise(multiplier=(0.8, 1.2), per_channel=True, elementwise=False,
                                         p=r.white_balance)] if r.white_balance > 0 else []
        self._image = A.Compose([
            *balance,
            A.RandomBrightnessContrast(brightness_limit=(-0.2, 0.2), contrast_limit=(-0.2, 0.2), p=r.exposure),
            A.RandomGamma(gamma_limit=(70, 150), p=r.exposure),
            A.HueSaturationValue(hue_shift_limit=8, sat_shift_limit=25, val_shift_limit=15, p=r.hsv),
            A.GaussianBlur(blur_limit=(3, 5), sigma_limit=(0.3, 1.2), p=r.blur),
            A.MotionBlur(blur_limit=(3, 7), p=r.motion_blur),
            A.OneOf([A.GaussNoise(std_range=(0.01, 0.05)), A.ISONoise(color_shift=(0.01, 0.03), intensity=(0.05, 0.25)),
                     A.ShotNoise(scale_range=(0.01, 0.05))], p=r.noise),
            A.ImageCompression(quality_range=(40, 95), p=r.jpeg),
        ])

    @staticmethod
    def _seed(rng: np.random.Generator) -> int:
        return int(rng.integers(0, 2**31 - 1))

    def crop(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A crop's (h, w, 3) uint8 RGB, relit and recoloured (a new array; the input is kept)."""
        seed = self._seed(rng)  # drawn even when off, so switching one transform off leaves the others' draws
        if self.r.light == 0 and self.r.material == 0:
            return rgb
        self._crop.set_random_seed(seed)
        return self._crop(image=np.ascontiguousarray(rgb))["image"]

    def image(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """The composed (H, W, 3) uint8 image with the camera effects."""
        seed = self._seed(rng)
        if not self.r.per_image:
            return rgb
        self._image.set_random_seed(seed)
        return self._image(image=np.ascontiguousarray(rgb))["image"]

    def edge_sigma(self, rng: np.random.Generator) -> float:
        """Blur in pixels of one pasted object's edges (0: sharp)."""
        hit, sigma = rng.random(), rng.uniform(0.5, 1.5)
        return float(sigma) if hit < self.r.edges else 0.0

    def occluder_count(self, rng: np.random.Generator) -> int:
        """How many distractor crops are pasted over one object."""
        hit, count = rng.random(), int(rng.integers(1, 3))
        return count if hit < self.r.occluders else 0
