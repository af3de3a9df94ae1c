"""Online recalibration: detect a change of the cell, say which module changed, re-learn only that module.

``OnlineLearner`` (learner.py) orchestrates one sample at a time: the change test (detector.py), the hypotheses
weighed after an alarm (hypotheses.py), structural updates (structural.py); ``OnlineController``
(controller.py) runs it inside a servo loop; ``ChangeEvent`` (events.py) is what it reports.
"""

from durablevs.online.controller import OnlineController
from durablevs.online.events import ChangeEvent
from durablevs.online.learner import OnlineLearner

__all__ = ["OnlineLearner", "OnlineController", "ChangeEvent"]
