"""Learning a DVSModel from joints (or actions) and pixels: ``durablevs.learning.learn.learn`` returns a
``LearnResult``.

The package does not re-export ``learn``: a package attribute ``learn`` (the function) would shadow the
submodule ``durablevs.learning.learn``, which ``import durablevs.learning.learn as L`` and monkeypatching
need; the top-level ``durablevs`` API re-exports ``learn`` and ``LearnResult``.
"""
