"""Task-completion criteria: did the tracked motion do what the demonstration did (issue 12)?

Each verb has a *task condition* — a geometric test on the tool's and the object's poses at one frame
(:mod:`.events`): the knife's edge on the food's top, the source mug tilted with its lip over the
receiver, the brush's bristles on the board, the sheet between the open blades, the spoon's head inside
the bowl. The same test runs on the demonstration's reference (its *task frames*) and on the simulated
poses; an episode is completed when the simulation met the condition at most of the demo's task frames
it reached (:class:`TaskCompletion`). The criteria belong to the verb, not to a demo generator, so a
converted recording of a registered task is judged the same way.
"""

from dexfuture.data.completion.events import event_fn, registered_verbs, task_events
from dexfuture.data.completion.judge import CompletionRule, TaskCompletion

__all__ = ["CompletionRule", "TaskCompletion", "event_fn", "registered_verbs", "task_events"]
