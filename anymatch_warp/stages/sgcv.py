"""Sample-level geometric consistency verification (SGCV, paper section 3.4 and 4.1).

A matcher is run on the single-modal pair (the source image and its inpainted novel view); its
matches are scored against the exact ground truth the renderer produced (``corr0to1``,
``visible0`` of :func:`anymatch_warp.stages.views.synthesize_views`), and the pair is kept when
PCK@τ ≥ η (paper: τ = 5 px, η = 0.6, RoMa as matcher).

    verdict = sgcv_pair(image0, image1, res.corr0to1[b], res.visible0[b], make_matcher("dis"))
    verdict.kept, verdict.pck, verdict.to_dict()   # the scores go into the dataset index
    verdicts = sgcv_batch(image0, images1, res.corr0to1, res.visible0, make_matcher("kornia-sift"))

(The ``anymatch-warp verify`` command is another thing: it re-checks a written dataset's ground
truth, :mod:`anymatch_warp.data.checks`. The render option ``verify`` turns SGCV on or off, and a
pair's ``backends.verify`` names the matcher SGCV used.)

Differences from the paper's text, on purpose:
    - The paper writes EPE as a *squared* norm (eq. 6) and then thresholds it at τ *pixels*
      (eq. 7); a squared distance in px² against a px threshold is a unit slip, so EPE here is
      the plain Euclidean distance ‖x1 − x̂1‖ in pixels, as RoMa's dense benchmark computes it.
    - The paper divides by all N matches; here PCK is over the matches that *have* ground truth
      (x0 inside view 0's visible region), as RoMa's benchmark averages over pixels with a valid
      GT. Matches without GT say nothing about geometric consistency. ``n_matches`` and
      ``n_valid`` are both reported, so the paper's ratio is ``pck * n_valid / n_matches``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal, Mapping

import numpy as np

from anymatch_warp.config import config_from_dict
from anymatch_warp.errors import ConfigError, ShapeError
from anymatch_warp.kernels.arrays import is_torch, to_numpy
from anymatch_warp.metrics import PckBatchResult, pck, pck_batch
from anymatch_warp.models.matchers import DEFAULT_SGCV_MATCHER, MATCHERS, Matcher, Matches


@dataclass(frozen=True)
class SgcvConfig:
    """SGCV settings (paper section 4.1).

    Attributes:
        tau: pixel threshold τ of the kept-or-not decision (paper: 5 px).
        eta: minimum PCK@τ, a fraction in [0, 1] (paper: 0.6).
        thresholds: pixel thresholds whose PCK is reported with every verdict.
        matcher: the matcher (``models.matchers.make_matcher``): ``sift`` (OpenCV SIFT + ratio
            test, no weights; robust to the paper's large motions), ``kornia-sift`` (SIFT on torch
            through kornia, batched on the run's device, no weights; its verdicts agree with
            ``sift``'s), ``dis`` (dense DIS optical flow, no weights; small motions only),
            ``loftr`` (kornia, local weights), ``roma`` (romatch, local weights) or ``command``
            (an external program, ``matcher_options`` ``command``).
        matcher_weights: local weights file of ``loftr`` / ``roma``.
        matcher_options: other keyword options of the matcher (e.g. ``dinov2_weights`` of
            ``roma``, ``ratio`` of ``sift``).
    """

    tau: float = 5.0
    eta: float = 0.6
    thresholds: tuple[float, ...] = (1.0, 3.0, 5.0)
    matcher: Literal["sift", "kornia-sift", "dis", "loftr", "roma", "command"] = DEFAULT_SGCV_MATCHER
    matcher_weights: str | None = None
    matcher_options: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.tau) and self.tau > 0):
            raise ConfigError(f"verify tau: expected pixels > 0, got {self.tau!r}")
        if not 0.0 <= float(self.eta) <= 1.0:
            raise ConfigError(f"verify eta: expected a fraction in [0, 1], got {self.eta!r}")
        ts = tuple(float(t) for t in self.thresholds)
        if not ts or not all(np.isfinite(t) and t > 0 for t in ts):
            raise ConfigError(f"verify thresholds: expected pixel values > 0, got {self.thresholds!r}")
        object.__setattr__(self, "thresholds", ts)
        if self.matcher not in MATCHERS:
            raise ConfigError(f"verify matcher: expected one of {sorted(MATCHERS)}, got {self.matcher!r}")
        if not isinstance(self.matcher_options, Mapping):
            raise ConfigError(f"verify matcher_options: expected a mapping, got {self.matcher_options!r}")

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> "SgcvConfig":
        """Build from a mapping, rejecting unknown keys (ConfigError)."""
        return config_from_dict(cls, values, "verify")


@dataclass(frozen=True)
class Verdict:
    """SGCV result for one pair.

    Attributes:
        kept: True when ``pck`` ≥ η.
        pck: PCK@τ, a fraction in [0, 1].
        pck_at: {threshold px: PCK fraction} for the config's thresholds.
        n_matches: matches the matcher returned.
        n_valid: matches with ground truth.
        matcher: the matcher's name.
        mean_epe: mean EPE in pixels over valid matches (NaN when none).
    """

    kept: bool
    pck: float
    pck_at: dict[float, float]
    n_matches: int
    n_valid: int
    matcher: str
    mean_epe: float = field(default=float("nan"))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready scores for the dataset index (``pck_at`` keys as strings like ``"5"``)."""
        d = asdict(self)
        d["pck_at"] = {f"{k:g}": v for k, v in self.pck_at.items()}
        d["mean_epe"] = None if not np.isfinite(self.mean_epe) else self.mean_epe
        return d


def score_matches(matches: Matches, corr0to1: Any, visible0: Any, matcher_name: str,
                  config: SgcvConfig | None = None) -> Verdict:
    """The SGCV verdict for given matches (a matcher already run), see :func:`sgcv_pair`."""
    cfg = config or SgcvConfig()
    taus = tuple(dict.fromkeys(cfg.thresholds + (cfg.tau,)))
    r = pck(matches.kpts0, matches.kpts1, corr0to1, visible0, thresholds=taus)
    value = r.pck_at[cfg.tau]
    return Verdict(
        kept=bool(value >= cfg.eta),
        pck=value,
        pck_at={t: r.pck_at[t] for t in cfg.thresholds},
        n_matches=r.n_matches,
        n_valid=r.n_valid,
        matcher=matcher_name,
        mean_epe=r.mean_epe,
    )


def sgcv_pair(image0: Any, image1: Any, corr0to1: Any, visible0: Any, matcher: Matcher,
                config: SgcvConfig | None = None) -> Verdict:
    """Run ``matcher`` on a pair and keep it when PCK@τ ≥ η.

    Args:
        image0: (H, W, 3) uint8 RGB, the source image (view 0).
        image1: (H1, W1, 3) uint8 RGB, the inpainted novel view (view 1).
        corr0to1: (H, W, 2) float32, ground-truth position in view 1 of each view-0 pixel, NaN where none.
        visible0: (H, W) bool, view-0 pixel visible in view 1.
        matcher: any :class:`~anymatch_warp.models.matchers.Matcher`.
        config: τ, η and reported thresholds; default paper values.

    Returns:
        a :class:`Verdict`; a pair without any valid match has PCK 0 and is dropped (unless η = 0).
    """
    return score_matches(matcher.match(image0, image1), corr0to1, visible0, matcher.name, config)


def _verdicts(r: PckBatchResult, matcher_name: str, cfg: SgcvConfig) -> list[Verdict]:
    """One :class:`Verdict` per pair of a batched PCK (as :func:`score_matches` builds it)."""
    host = {t: r.pck_at[t].cpu().numpy() for t in r.pck_at}
    n_matches, n_valid, mean_epe = r.n_matches.cpu().numpy(), r.n_valid.cpu().numpy(), r.mean_epe.cpu().numpy()
    out = []
    for i in range(len(n_matches)):
        value = float(host[cfg.tau][i])
        out.append(Verdict(
            kept=bool(value >= cfg.eta),
            pck=value,
            pck_at={t: float(host[t][i]) for t in cfg.thresholds},
            n_matches=int(n_matches[i]),
            n_valid=int(n_valid[i]),
            matcher=matcher_name,
            mean_epe=float(mean_epe[i]),
        ))
    return out


def sgcv_batch(images0: Any, images1: Any, corr0to1: Any, visible0: Any, matcher: Matcher,
                 config: SgcvConfig | None = None) -> list[Verdict]:
    """:func:`sgcv_pair` over a batch: one call for B pairs.

    A matcher with ``match_batch`` (:class:`~anymatch_warp.models.matchers.KorniaSiftMatcher`,
    :class:`~anymatch_warp.models.matchers.LoftrMatcher`) matches all B pairs in one call on its
    device, and PCK is computed there too (:func:`~anymatch_warp.metrics.pck_batch`, equal to
    :func:`sgcv_pair`'s scores of the same matches); any other matcher runs pair by pair on the host.

    Args:
        images0: (B, H, W, 3) uint8 RGB, or one (H, W, 3) image shared by all B views (numpy or torch).
        images1: (B, H1, W1, 3) uint8 RGB.
        corr0to1: (B, H, W, 2) float32; visible0: (B, H, W) bool (as ``synthesize_views`` returns).

    Returns:
        B verdicts, in order.
    """
    cfg = config or SgcvConfig()
    a, b, c, v = (x if is_torch(x) else to_numpy(x) for x in (images0, images1, corr0to1, visible0))
    if c.ndim != 4:
        raise ShapeError("corr0to1", "(B, H, W, 2)", tuple(c.shape))
    n = c.shape[0]
    if v.ndim != 3 or v.shape[0] != n:
        raise ShapeError("visible0", f"(B, H, W) with B={n}", tuple(v.shape))
    if b.ndim != 4 or b.shape[0] != n:
        raise ShapeError("images1", f"(B, H1, W1, 3) with B={n}", tuple(b.shape))
    if a.ndim not in (3, 4) or (a.ndim == 4 and a.shape[0] != n):
        raise ShapeError("images0", f"(B, H, W, 3) with B={n} or (H, W, 3)", tuple(a.shape))
    if hasattr(matcher, "match_batch"):
        m = matcher.match_batch(a, b)
        taus = tuple(dict.fromkeys(cfg.thresholds + (cfg.tau,)))
        return _verdicts(pck_batch(m.kpts0, m.kpts1, c, v, m.valid, thresholds=taus), matcher.name, cfg)
    a, b, c, v = to_numpy(a), to_numpy(b), to_numpy(c), to_numpy(v)
    if a.ndim == 3:
        a = np.broadcast_to(a, (n,) + a.shape)
    return [sgcv_pair(a[i], b[i], c[i], v[i], matcher, cfg) for i in range(n)]
