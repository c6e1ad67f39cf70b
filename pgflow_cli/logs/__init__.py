"""Flight logs: the folder ``DIR/<UTC time>-<name>/`` written by ``sim`` and ``fly``.

Files in a log folder:

``log.csv``
    One row per drone per tick, columns :data:`LOG_COLUMNS`.  Floats are
    written as Python's shortest round-trip repr, so reading a log gives back
    exactly the float64 values the loop used (``replay --resimulate`` relies
    on it) and the same run always gives the same bytes.  Written through to
    the operating system at every tick (:class:`LogWriter` has the policy).
``events.csv``
    :data:`EVENT_COLUMNS`: goals reached, landings, collisions, geofence
    breaches, overruns, safety responses.  Flushed as written.
``ticks.csv``
    :data:`TICK_COLUMNS`: wall-clock timing of each tick (not deterministic,
    which is why it is not in ``log.csv``).  Written through every tick.
``scenario.yaml``
    The resolved scenario, every default written out; mesh files are copied
    to ``meshes/`` and the scenario points at the copies.
``meshes.npz``
    The building meshes as flown (``names``, ``vertices_<i>``, ``faces_<i>``).
``meta.json``
    Schema version, pgflow version, scenario hash, seed, rate, frame
    convention, start time, command line, and the flight set-up that the
    report needs (drones, radii, goals, arena bounds, mission rules).

Modules: :mod:`~pgflow_cli.logs.records` (columns, limits, the records read
back), :mod:`~pgflow_cli.logs.write` (the folder and its recorder),
:mod:`~pgflow_cli.logs.read` (reading any folder back, damaged or hostile).
"""

from pgflow_cli.logs.read import read_events, read_log, read_meshes, read_meta, read_setup
from pgflow_cli.logs.records import (EVENT_COLUMNS, FRAME, LOG_COLUMNS, SCHEMA_VERSION, TICK_COLUMNS, FlightLog,
                                     FlightSetup, LogError, MeshRecord, mesh_records)
from pgflow_cli.logs.write import LogWriter, new_log_dir, start_log

__all__ = ["EVENT_COLUMNS", "FRAME", "LOG_COLUMNS", "SCHEMA_VERSION", "TICK_COLUMNS", "FlightLog", "FlightSetup",
           "LogError", "LogWriter", "MeshRecord", "mesh_records", "new_log_dir", "read_events", "read_log",
           "read_meshes", "read_meta", "read_setup", "start_log"]
