"""Learning a DVSModel from joints (or actions) and pixels: ``learn`` returns a ``LearnResult``."""

from durablevs.learning.learn import LearnResult, learn

__all__ = ["LearnResult", "learn"]
