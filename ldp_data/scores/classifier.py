"""Demo-SCORE-style success classifier: a small MLP tells the states of successful episodes
from those of failed ones (Chen et al., 2025, train on rollouts and filter demonstrations by it).

Trained on episodes whose ``success`` is known, ``folds``-fold cross-validated *by episode*;
an episode's score is the mean predicted probability of success over its states — from the
fold model that did not see it when its success is known, and from the average of the fold
models when it is not. The cross-validated episode accuracy and AUC come with the result: a
classifier near chance says the states do not separate success from failure.
"""

from __future__ import annotations

import numpy as np


def train_mlp(x: np.ndarray, y: np.ndarray, *, hidden: int = 64, epochs: int = 60, seed: int = 0,
              weight_decay: float = 1e-3) -> object:
    import torch

    torch.set_num_threads(1)  # a tiny net: threads only contend
    torch.manual_seed(seed)
    d = x.shape[1]
    net = torch.nn.Sequential(torch.nn.Linear(d, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, hidden),
                              torch.nn.ReLU(), torch.nn.Linear(hidden, 1))
    xt = torch.as_tensor(x, dtype=torch.float32)
    yt = torch.as_tensor(y, dtype=torch.float32)
    pos = float(y.mean())
    w = torch.where(yt > 0.5, 0.5 / max(pos, 1e-6), 0.5 / max(1 - pos, 1e-6))  # balanced classes
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=weight_decay)
    g = torch.Generator().manual_seed(seed)
    batch = 2048
    for _ in range(epochs):
        perm = torch.randperm(len(xt), generator=g)
        for i in range(0, len(xt), batch):
            b = perm[i : i + batch]
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(net(xt[b]).squeeze(1), yt[b], weight=w[b])
            loss.backward()
            opt.step()
    net.eval()
    return net


def predict(net: object, x: np.ndarray) -> np.ndarray:
    import torch

    with torch.no_grad():
        logits = net(torch.as_tensor(x, dtype=torch.float32)).squeeze(1)  # type: ignore[operator]
        return torch.sigmoid(logits).numpy().astype(np.float64)


def auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve (rank form); NaN with one class."""
    from scipy.stats import rankdata

    pos = labels.astype(bool)
    n1, n0 = int(pos.sum()), int((~pos).sum())
    if n1 == 0 or n0 == 0:
        return float("nan")
    r = rankdata(scores)
    return float((r[pos].sum() - n1 * (n1 + 1) / 2) / (n1 * n0))
