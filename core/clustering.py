# SPDX-License-Identifier: GPL-3.0-or-later
"""Spherical k-means in spectral-angle space, with merging of near-duplicate clusters.

Used by :func:`.sam.propose_materials` (automatic material proposal, the paper's future work).
The vectors are unit-normalised spectra, so the cosine between two of them is the cosine of
their spectral angle and the clustering is blind to brightness (illumination, albedo scale),
exactly like SAM itself.

Algorithm
---------
1. *Seeding*: k-means++ (Arthur and Vassilvitskii 2007) with the squared chord distance
   ``|u - c|^2 = 2 (1 - cos angle)``, from a seeded ``numpy.random.Generator``; seeding stops
   early when every remaining vector coincides with a seed.
2. *Lloyd iterations*: assign every vector to the centroid of largest cosine (ties: lowest
   index), move each centroid to the normalised sum of its members; a cluster left empty is
   dropped. Stops when no assignment changes or after ``max_iter`` rounds.
3. *Merging*: while the two closest centroids are less than ``merge_angle_rad`` apart, merge
   them (the normalised sum of all their members) and rerun the Lloyd iterations from the
   reduced set. So ``k`` is an upper bound: a tight material split in two by k-means is put
   back together, two materials farther apart than the merge angle are not.
"""

from __future__ import annotations

import numpy as np


def _normalise_rows(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def kmeans_pp_seeds(unit: np.ndarray, k: int, rng: np.random.Generator) -> np.ndarray:
    """Indices of up to ``k`` k-means++ seeds among unit vectors ``unit`` (n, B)."""
    n = unit.shape[0]
    seeds = [int(rng.integers(n))]
    dist2 = np.maximum(2.0 - 2.0 * (unit @ unit[seeds[0]]), 0.0)
    while len(seeds) < k:
        total = dist2.sum()
        if not total > 0.0:
            break
        nxt = int(rng.choice(n, p=dist2 / total))
        seeds.append(nxt)
        dist2 = np.minimum(dist2, np.maximum(2.0 - 2.0 * (unit @ unit[nxt]), 0.0))
    return np.asarray(seeds)


def lloyd(unit: np.ndarray, centroids: np.ndarray, max_iter: int = 100):
    """Spherical Lloyd iterations from ``centroids`` (k, B); empty clusters are dropped.

    Returns
    -------
    centroids : (k', B) unit vectors, k' <= k
    assign : (n,) int index of each vector's centroid
    """
    assign = None
    for _ in range(max_iter):
        new = np.argmax(unit @ centroids.T, axis=1)
        if assign is not None and np.array_equal(new, assign):
            break
        used = np.unique(new)
        if used.size < centroids.shape[0]:  # drop empty clusters, relabel 0..k'-1
            new = np.searchsorted(used, new)
        assign = new
        members = np.zeros((used.size, unit.shape[0]))
        members[assign, np.arange(unit.shape[0])] = 1.0
        centroids = _normalise_rows(members @ unit)
    return centroids, assign


def _closest_pair(centroids: np.ndarray):
    cos = np.clip(centroids @ centroids.T, -1.0, 1.0)
    np.fill_diagonal(cos, -np.inf)
    i, j = np.unravel_index(np.argmax(cos), cos.shape)
    return int(i), int(j), float(np.arccos(cos[i, j]))


def spherical_kmeans(unit: np.ndarray, k: int, merge_angle_rad: float,
                     rng: np.random.Generator, max_iter: int = 100):
    """Cluster unit vectors by angle, merging clusters closer than ``merge_angle_rad``.

    Parameters
    ----------
    unit : (n, B) float64
        Unit-normalised spectra (n >= 1).
    k : int
        Upper bound on the number of clusters.
    merge_angle_rad : float
        Centroids closer than this are merged.
    rng : numpy.random.Generator
    max_iter : int
        Lloyd rounds per (re)start.

    Returns
    -------
    centroids : (k', B) unit vectors
    assign : (n,) int cluster index per vector
    """
    centroids = unit[kmeans_pp_seeds(unit, max(1, int(k)), rng)]
    centroids, assign = lloyd(unit, centroids, max_iter)
    while centroids.shape[0] > 1:
        i, j, angle = _closest_pair(centroids)
        if angle >= merge_angle_rad:
            break
        merged = unit[(assign == i) | (assign == j)].sum(axis=0)
        keep = np.ones(centroids.shape[0], dtype=bool)
        keep[j] = False
        centroids = centroids.copy()
        centroids[i] = merged / np.linalg.norm(merged)
        centroids, assign = lloyd(unit, centroids[keep], max_iter)
    return centroids, assign
