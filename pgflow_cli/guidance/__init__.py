"""PGFlow guidance: potential-flow velocity commands for many vehicles among buildings (paper section III).

- :mod:`~pgflow_cli.guidance.law`: :class:`Guidance`, the flow at each vehicle, the command law with its
  stagnation tie-break, and the surface guard;
- :mod:`~pgflow_cli.guidance.onsets`: one step's point elements (goal sinks, vehicle sources);
- :mod:`~pgflow_cli.guidance.responses`: the buildings' response (exact, coupled, scale), numerics only;
- :mod:`~pgflow_cli.guidance.build`: the effects of setting up: method choice, disk cache, BLAS threads.
"""

from pgflow_cli.guidance.law import Guidance, command_velocity, stall_terms
from pgflow_cli.guidance.onsets import Onsets
from pgflow_cli.guidance.responses import SCALE_FAR_FACTOR

__all__ = ["SCALE_FAR_FACTOR", "Guidance", "Onsets", "command_velocity", "stall_terms"]
