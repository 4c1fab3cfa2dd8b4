"""The peers' detectors, re-implemented to run beside ours in `benchmarks/peers.py`.

Each is fit on nominal episodes' observations (a list of [T, d] arrays) and gives a per-step
anomaly score [T] for an episode (higher = anomalous; NaN where it gives none):

* :class:`Dexter` (Nasvytis et al., AAMAS 2024; `LinasNas/DEXTER`,
  `src/detectors/DEXTER/DEXTER_detector.py`, the `DEXTER_Detector` their tables use): the
  observations cut into non-overlapping windows of 10 steps from the episode's start, tsfresh's
  `EfficientFCParameters` features of each dimension's window, a mean imputer, one
  scikit-learn `IsolationForest(random_state=2023)` per dimension; a window's score is the
  mean over dimensions of `-decision_function`, given to each of its 10 steps (their
  scores see up to 9 steps ahead; the steps after the last whole window get none).
  ``features="minimal"`` swaps in tsfresh's `MinimalFCParameters` (where the efficient set
  is too slow for a machine).
* :class:`Deedee` (Aljaafari et al. 2025, arXiv 2510.21638), from the paper's abstract only
  (its code was not read): two statistics of the same windows, the distance of the window's
  mean from the nominal mean (in nominal scales per dimension) and one minus the largest RBF
  kernel similarity of the window's summary (mean and standard deviation per dimension,
  standardised) to a summary of the nominal windows (k-means centres, scikit-learn), each
  standardised on the nominal windows and summed.
* PEDM (Haider et al. 2023; `FraunhoferIKS/pedm-ood`): a probabilistic ensemble dynamics
  model's per-step prediction error. That is our `EnsembleDynamics` with its one-step score
  (`uaq_monitor.train.dynamics`, ``kind="ensemble"``): :func:`pedm_scores`.
"""

from __future__ import annotations

import numpy as np

#: DEXTER's window (``batch_size = 10`` in `train_test_detector_discrete_env.py`).
WINDOW = 10


def windows(obs: np.ndarray) -> np.ndarray:
    """The non-overlapping windows [n, WINDOW, d] of one episode's observations [T, d]."""
    obs = np.asarray(obs, float)
    n = len(obs) // WINDOW
    return obs[: n * WINDOW].reshape(n, WINDOW, obs.shape[1])


def per_step(window_scores: np.ndarray, length: int) -> np.ndarray:
    """A window's score given to each of its steps; NaN after the last whole window."""
    out = np.full(length, np.nan)
    out[: len(window_scores) * WINDOW] = np.repeat(window_scores, WINDOW)
    return out


class Dexter:
    """DEXTER: tsfresh window features and one isolation forest per dimension."""

    def __init__(self, features: str = "efficient") -> None:
        from tsfresh.feature_extraction import settings

        self.fc = (settings.EfficientFCParameters() if features == "efficient"
                   else settings.MinimalFCParameters())  # fmt: skip
        self.features = features

    def _features(self, wins: np.ndarray) -> list[np.ndarray]:
        """Per dimension, the features [n, F] of n windows (one tsfresh call per dimension)."""
        import pandas as pd
        from tsfresh import extract_features

        n, w, d = wins.shape
        out = []
        for j in range(d):
            df = pd.DataFrame({"id": np.repeat(np.arange(n), w), "time": np.tile(np.arange(w), n),
                               "value": wins[:, :, j].ravel()})  # fmt: skip
            x = extract_features(df, column_id="id", column_sort="time", column_value="value",
                                 default_fc_parameters=self.fc, disable_progressbar=True,
                                 n_jobs=0)  # fmt: skip
            out.append(x.sort_index().to_numpy(float))
        return out

    def fit(self, episodes: list[np.ndarray]) -> Dexter:
        from sklearn.ensemble import IsolationForest
        from sklearn.impute import SimpleImputer

        wins = np.concatenate([windows(e) for e in episodes])
        if not len(wins):
            raise ValueError(f"no nominal episode is {WINDOW} steps long")
        feats = self._features(wins)
        self.imputers = [SimpleImputer(strategy="mean", keep_empty_features=True).fit(f)
                         for f in feats]  # fmt: skip
        self.forests = [IsolationForest(random_state=2023).fit(imp.transform(f))
                        for imp, f in zip(self.imputers, feats, strict=True)]  # fmt: skip
        return self

    def score_many(self, episodes: list[np.ndarray]) -> list[np.ndarray]:
        """Per-step scores of several episodes (one feature extraction for all windows)."""
        wins = [windows(e) for e in episodes]
        counts = [len(w) for w in wins]
        if not sum(counts):
            return [np.full(len(e), np.nan) for e in episodes]
        feats = self._features(np.concatenate([w for w in wins if len(w)]))
        score = np.mean([-forest.decision_function(imp.transform(f))
                         for imp, forest, f in zip(self.imputers, self.forests, feats,
                                                   strict=True)], axis=0)  # fmt: skip
        cuts = np.cumsum(counts)[:-1]
        return [per_step(s, len(e)) for s, e in zip(np.split(score, cuts), episodes, strict=True)]


class Deedee:
    """DEEDEE as its abstract describes it: a window's mean against the nominal mean, and its
    RBF similarity to a summary of the nominal windows."""

    def __init__(self, centres: int = 32, seed: int = 0) -> None:
        self.centres, self.seed = centres, seed

    @staticmethod
    def _summary(wins: np.ndarray) -> np.ndarray:
        return np.concatenate([wins.mean(axis=1), wins.std(axis=1)], axis=1)

    def _stats(self, wins: np.ndarray) -> np.ndarray:
        mean_dist = np.linalg.norm((wins.mean(axis=1) - self.mu) / self.sd, axis=1)
        z = (self._summary(wins) - self.s_mu) / self.s_sd
        d2 = ((z[:, None, :] - self.kmeans.cluster_centers_[None]) ** 2).sum(axis=2)
        sim = np.exp(-self.gamma * d2).max(axis=1)
        return np.stack([mean_dist, 1.0 - sim], axis=1)

    def fit(self, episodes: list[np.ndarray]) -> Deedee:
        from sklearn.cluster import KMeans

        wins = np.concatenate([windows(e) for e in episodes])
        flat = wins.reshape(-1, wins.shape[2])
        self.mu, self.sd = flat.mean(axis=0), flat.std(axis=0) + 1e-12
        summ = self._summary(wins)
        self.s_mu, self.s_sd = summ.mean(axis=0), summ.std(axis=0) + 1e-12
        z = (summ - self.s_mu) / self.s_sd
        self.kmeans = KMeans(min(self.centres, len(z)), n_init=4, random_state=self.seed).fit(z)
        self.gamma = 1.0 / z.shape[1]  # scikit-learn's default RBF width on standardised inputs
        st = self._stats(wins)
        self.st_mu, self.st_sd = st.mean(axis=0), st.std(axis=0) + 1e-12
        return self

    def score_many(self, episodes: list[np.ndarray]) -> list[np.ndarray]:
        out = []
        for e in episodes:
            wins = windows(e)
            s = ((self._stats(wins) - self.st_mu) / self.st_sd).sum(axis=1) if len(wins) else []
            out.append(per_step(np.asarray(s, float), len(e)))
        return out


def pedm_scores(monitor, episode) -> np.ndarray:
    """PEDM's per-step score for a recorded ``GuardedEpisode``: minus the one-step score of an
    ensemble dynamics model (``monitor``, a ``TransitionMonitor``) on each transition the
    episode made (its last step has no next observation: NaN)."""
    obs = np.asarray(episode.observations, np.float32)
    acts = np.array([r.executed_action for r in episode.records], np.int64)
    out = np.full(len(obs), np.nan)
    if len(obs) > 1:
        out[:-1] = -monitor.score_batch(obs[:-1], acts[:-1], obs[1:])
    return out
