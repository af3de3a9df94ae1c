"""Wrong detections in a new sample, excluded before the change test (issue 16, item 3).

Index letters: c cameras, m features, G detection groups (markers; 4 features each).

A wrong corner, a swapped marker id or a misread orientation in one sample would alarm the change test and
start an attribution whose hypotheses (camera moved, marker moved) it can only dismiss a few samples later. It
looks different from a real change: it is sparse within its camera (the camera's other features fit), and it
does not persist. The screen uses both:

* a camera is *consistent* in this sample when the lower median of its features' normalised squared residuals z
  (the ceil(N / 2)-th smallest of N; chi-square(2) when nothing changed: median 1.39) is at most
  ``CAMERA_MEDIAN_MAX`` (its 99 % point), i.e. at least half of its features fit: a camera that sees two markers,
  one of them misread, or three with six wrong corners among them, still counts (the plain median, the mean of
  the two middle values, let one wrong value in and called such a camera moved); a moved camera shifts all its
  features by more and is not consistent, so nothing of it is excluded and the test sees the whole move;
* in a consistent camera, a feature with z > ``Z_OUT`` (chi-square(2) tail 1e-5) is a wrong corner, and a
  marker with at least 3 of its 4 corners beyond ``Z_MARKER`` (tail 1e-2) a wrong marker (all 4 excluded);
* a wrong marker flagged in two cameras of the same sample, or in the same camera in consecutive sightings (the
  samples in between did not show it to that camera: a wrist camera sweeps past a table marker), and seen normal
  by no other camera, is not excluded: that is what a moved marker (or tool) looks like, and the
  change test must see it. (Single wrong corners are always excluded: the test drops the worst feature
  anyway, and a real change moves more.)

At most a share ``MAX_EXCLUDED`` of a camera's observed features is excluded per sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import stats

Z_OUT = float(stats.chi2.isf(1e-5, 2))  # 23.0
Z_MARKER = float(stats.chi2.isf(1e-2, 2))  # 9.2
CAMERA_MEDIAN_MAX = float(stats.chi2.isf(1e-2, 2))  # 9.2: a third of a camera's features wrong keeps it below
MAX_EXCLUDED = 0.5


@dataclass
class DetectionScreen:
    """Stateful screen over a stream of samples (one per ``__call__``). ``excluded``: total observations
    excluded; ``history``: per sample, the number excluded."""

    z_out: float = Z_OUT
    z_marker: float = Z_MARKER
    camera_median_max: float = CAMERA_MEDIAN_MAX
    excluded: int = 0
    history: list = field(default_factory=list)
    previous: set = field(default_factory=set)  # (camera, marker) flagged the last time that camera saw it

    def __call__(self, z: np.ndarray) -> np.ndarray:
        """z (c, m) normalised squared residuals of one sample (NaN: unobserved) -> (c, m) bool, the
        observations to exclude as wrong detections."""
        c, m = z.shape
        fin = np.isfinite(z)
        out = np.zeros((c, m), bool)
        flagged: dict = {}  # (camera, marker) -> mask (m,)
        whole: set = set()  # (camera, marker) flagged as a wrong marker
        for k in range(c):
            if fin[k].sum() < 4:
                continue
            zs = np.sort(z[k][fin[k]])
            if float(zs[(len(zs) - 1) // 2]) > self.camera_median_max:  # the lower median
                continue  # the camera as a whole does not fit: a change, not a wrong detection
            zk = np.where(fin[k], z[k], 0.0)
            bad = zk > self.z_out
            grp = np.zeros(0, bool)
            if m % 4 == 0:
                grp = ((zk > self.z_marker) & fin[k]).reshape(-1, 4).sum(-1) >= 3
                bad |= np.repeat(grp, 4) & fin[k]
            if bad.sum() > MAX_EXCLUDED * fin[k].sum():
                continue
            whole |= {(k, int(g)) for g in np.flatnonzero(grp)}
            for j in np.flatnonzero(bad):
                g = int(j // 4) if m % 4 == 0 else int(j)
                flagged.setdefault((k, g), np.zeros(m, bool))[j] = True
        markers = [g for _, g in whole]
        for (k, g), sel in flagged.items():
            normal_elsewhere = m % 4 == 0 and any(
                fin[i, 4 * g:4 * g + 4].all() and (z[i, 4 * g:4 * g + 4] <= self.z_marker).all()
                for i in range(c) if i != k)
            if (k, g) in whole and not normal_elsewhere and (markers.count(g) >= 2 or (k, g) in self.previous):
                continue  # persistent or seen by two cameras, and normal in none: a real change of that marker
            out[k] |= sel
        if m % 4 == 0:  # a marker the camera did not see keeps its state: sightings, not samples, are consecutive
            seen = {(k, g) for k in range(c) for g in range(m // 4) if fin[k, 4 * g:4 * g + 4].any()}
            self.previous = (self.previous - seen) | whole
        else:
            self.previous = whole
        n = int(out.sum())
        self.excluded += n
        self.history.append(n)
        return out
