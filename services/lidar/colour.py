"""Cone colour from the reflectivity pattern across rings.

Each class is a height profile of reflectivity (Ouster calibrated scale: 0..100 Lambertian, > 100
retro-reflective): blue = dark body with a white (retro-reflective) band, yellow = bright body with a black
band, small orange = mid body with one white band, big orange = a taller cone with two white bands. Defaults
are those of the FS cones as the simulator models them (body 25 / 70 / 45, white 200, black 4; bands as
fractions of the cone height); a real sensor's values belong in [services.lidar.colour].

Per point of height h above ground and reflectivity q, the likelihood of class k is a mixture: the probability
that h lies in each band (soft edges, sigma_h for ground/beam errors) times a log-normal around that band's
reflectivity, plus a uniform outlier term; a point above the class's cone top only fits the outlier term.
The cluster's class scores are summed log-likelihoods, tempered to an effective sample size (neighbouring
returns are correlated) and normalised: the best class's posterior is the confidence; below `min_confidence`
or with too few points the colour is UNKNOWN.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.special import ndtr

from schemas.enums import ConeColour
from services.lidar.cone_model import BIG, SMALL


@dataclass(frozen=True)
class ColourClass:
    code: int
    height: float
    body: float
    bands: tuple[tuple[float, float, float], ...]  # (lower, upper fraction of height, reflectivity)


def default_classes(blue: float = 25.0, yellow: float = 70.0, orange: float = 45.0, white: float = 200.0,
                    black: float = 4.0) -> tuple[ColourClass, ...]:
    small_band, big_bands = (0.40, 0.65), ((0.30, 0.45), (0.60, 0.75))
    return (ColourClass(ConeColour.BLUE, SMALL.height, blue, ((*small_band, white),)),
            ColourClass(ConeColour.YELLOW, SMALL.height, yellow, ((*small_band, black),)),
            ColourClass(ConeColour.ORANGE, SMALL.height, orange, ((*small_band, white),)),
            ColourClass(ConeColour.BIG_ORANGE, BIG.height, orange, tuple((*b, white) for b in big_bands)))


@dataclass(frozen=True)
class ColourParams:
    classes: tuple[ColourClass, ...] = field(default_factory=default_classes)
    sigma_log: float = 0.3  # log-reflectivity spread around a band's value
    sigma_h: float = 0.025  # height error [m] (ground estimate, beam footprint)
    outlier: float = 0.05
    effective_points: float = 8.0
    min_points: int = 3
    min_confidence: float = 0.6


_LOG_SPAN = np.log(256.0)  # the uniform outlier density spans log reflectivity 0..log 256


def classify(params: ColourParams, label: np.ndarray, n_clusters: int, height: np.ndarray,
             reflectivity: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points (label in 0..K-1, height above ground, reflectivity) -> colour codes (K,) u1, confidence (K,)
    f4, and the posterior of BIG_ORANGE's size (K,) (used for the axis correction)."""
    scores, n = class_scores(params, label, n_clusters, height, reflectivity)
    return decide(params, scores, n)


def class_scores(params: ColourParams, label: np.ndarray, n_clusters: int, height: np.ndarray,
                 reflectivity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per cluster: the tempered log-likelihood of each class (K, C) and the point count (K,); scores of
    several scans of one cone add up (services.lidar.tracks)."""
    q = np.log(np.maximum(reflectivity.astype(np.float64), 1.0))
    h = height.astype(np.float64)
    k = len(params.classes)
    scores = np.zeros((n_clusters, k))
    norm = 1.0 / (params.sigma_log * np.sqrt(2 * np.pi))
    for j, cls in enumerate(params.classes):
        below_top = ndtr((cls.height + 0.03 - h) / params.sigma_h)
        p_band_total = np.zeros_like(h)
        lik = np.zeros_like(h)
        f_sigma = params.sigma_h / cls.height
        f = h / cls.height
        for lo, hi, refl in cls.bands:
            p = ndtr((f - lo) / f_sigma) - ndtr((f - hi) / f_sigma)
            p_band_total += p
            lik += p * norm * np.exp(-0.5 * ((q - np.log(refl)) / params.sigma_log) ** 2)
        lik += (1.0 - p_band_total) * norm * np.exp(-0.5 * ((q - np.log(cls.body)) / params.sigma_log) ** 2)
        total = (1 - params.outlier) * below_top * lik + params.outlier / _LOG_SPAN
        scores[:, j] = np.bincount(label, weights=np.log(total), minlength=n_clusters)
    n = np.bincount(label, minlength=n_clusters).astype(np.float64)
    temper = np.minimum(1.0, params.effective_points / np.maximum(n, 1.0))
    return scores * temper[:, None], n


def decide(params: ColourParams, scores: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Class scores (K, C) and point counts (K,) -> codes, confidence and P(big) as `classify` returns them."""
    z = scores - scores.max(axis=1, keepdims=True) if len(scores) else scores
    post = np.exp(z)
    post /= np.maximum(post.sum(axis=1, keepdims=True), 1e-300)
    best = post.argmax(axis=1)
    conf = post[np.arange(len(post)), best]
    codes = np.array([c.code for c in params.classes], dtype=np.uint8)[best]
    unknown = (conf < params.min_confidence) | (n < params.min_points)
    codes[unknown] = ConeColour.UNKNOWN
    big_j = [j for j, c in enumerate(params.classes) if c.height > SMALL.height + 0.05]
    p_big = post[:, big_j].sum(axis=1) if big_j else np.zeros(len(post))
    return codes, conf.astype(np.float32), p_big
