"""The names every layer shares: the primitives and the learned systems.

Defined here once, and imported from here by the simulator, the trainer, the
sweep, the robot adapter and their command lines. This module imports nothing,
so that the command-line parsers and the robot's run-folder reader stay free
of JAX.
"""

__all__ = ["LEARNED", "ORDER", "VARIANTS"]

#: the primitives PILCO learns, in the skill graph's order
LEARNED = ("fit", "align", "insertion")
#: every primitive of the skill graph, in order: the designed ones, then the learned ones
ORDER = ("approach", "contact") + LEARNED
#: the learned systems: the paper's lower-dimensional one ('low') or all dimensions
#: ('full'); '_pos': their position dimensions only (no velocities)
VARIANTS = ("low", "full", "low_pos", "full_pos")
