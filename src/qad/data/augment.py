"""EnvEdit-style feature augmentation: several view-feature files of the same viewpoints (e.g. features of
style-edited panoramas), one drawn per training episode.

``FeatureMix(stores, seed, train_ids)`` stands where a FeatureStore stands (``data.features``). Every use that
is not a training episode's (validation, prediction, any lookup by ``get``) reads the first store, so
validation sees the original features only. ``NavEnv.reset`` asks ``for_episode(episode)`` for the store an
episode reads: for a training episode (its ``instr_id`` in ``train_ids``), one of the stores drawn uniformly
from a generator seeded with ``seed``; each reset draws anew, so an episode met twice may read two files.
"""

from __future__ import annotations

import numpy as np

from ..errors import ConfigError


class FeatureMix:
    def __init__(self, stores, seed: int = 0, train_ids=()):
        stores = list(stores)
        if len(stores) < 2:
            raise ConfigError("feature augmentation needs at least two view-feature files")
        dims = {store.dim for store in stores}
        if len(dims) != 1:
            raise ConfigError(
                "the view-feature files of an augmentation differ in width: "
                + ", ".join(f"{store.path} ({store.dim})" for store in stores)
            )
        self.stores = stores
        self.seed = seed
        self.train_ids = set(train_ids)
        self._rng = np.random.default_rng(seed)
        self.draws = [0] * len(stores)  # how often each store was drawn (run statistics, tests)

    @property
    def paths(self) -> list[str]:
        return [str(store.path) for store in self.stores]

    def __getattr__(self, name):  # path, dim, width, keys, close ...: the first store's
        if name == "stores":
            raise AttributeError(name)
        return getattr(self.stores[0], name)

    def __contains__(self, key: str) -> bool:
        return key in self.stores[0]

    def get(self, scan: str, viewpoint: str) -> np.ndarray:
        return self.stores[0].get(scan, viewpoint)

    def check_covers(self, scan: str, viewpoints) -> None:
        for store in self.stores:
            store.check_covers(scan, viewpoints)

    def for_episode(self, episode):
        """The store ``episode`` reads: drawn for a training episode, the first otherwise."""
        if getattr(episode, "instr_id", None) not in self.train_ids:
            return self.stores[0]
        index = int(self._rng.integers(len(self.stores)))
        self.draws[index] += 1
        return self.stores[index]


def store_for(features, episode):
    """What an environment's agent on ``episode`` reads: ``features.for_episode`` where it draws, else itself."""
    pick = getattr(features, "for_episode", None)
    return pick(episode) if pick is not None else features
