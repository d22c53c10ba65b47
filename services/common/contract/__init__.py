"""The message contract of ComDrive: every type on the bus, one module per subject.

* :mod:`.scene` — the sim's loop: the scene (with its episode id and :class:`~.scene.EpisodeTracker`),
  the control that answers it and the summary at an episode's end;
* :mod:`.camera` — camera frames and the image limits;
* :mod:`.plan` — what the planner publishes: its plan of each cycle and the weights in force;
* :mod:`.style` — what the style service publishes: weight updates, decisions, counters;
* :mod:`.checks` — the validation helpers and constrained floats they share.

All types are ``msgspec.Struct`` s. They are encoded as msgpack on the bus (see
``services.common.bus``, the encoding tagged ``<TypeName>/v<SCHEMA_VERSION>``) and validated on
decode: every float must be finite (the :data:`~.checks.Finite` constraint, or a
``__post_init__`` check), and the ``__post_init__`` checks reject shapes that would otherwise
surface as a traceback deep inside a consumer. A struct that decoded is trusted from then on.
Which topic carries which type is written down in :mod:`services.common.keyexprs`.

Frames and units
----------------
* World frame: highway-env's road frame, metres. highway-env's ``y`` grows towards the
  higher lane indices (downwards on its rendering); headings are ``atan2(vy, vx)`` in that
  same frame, so all rotations below are ordinary right-handed maths in (x, y).
* Ego frame: origin at the ego's centre, ``x`` along its heading, ``y`` rotated +90°
  from it (towards higher lane indices on a straight highway).
* Time: ``sim_time_s`` is simulation time; trajectories are sampled every ``dt_s``.
"""

#: Version tag of this message contract; carried by the bus in every encoding tag.
#: v2: lane centrelines packed as float64 bytes (``LaneGeometry.centerline_xy``); agents, the
#: ego and lanes encoded as arrays of their fields in declaration order (``array_like``), not maps.
#: v3: every agent carries its yaw rate (``AgentState.yaw_rate_radps``). A v2 peer would drop the
#: field without a word (array_like ignores trailing fields); the tag makes it refuse the sample.
#: v4: every scene carries the id of its episode (``SceneState.episode_id``); a consumer asks it,
#: through :class:`~.scene.EpisodeTracker`, whether a new episode began, instead of guessing from the step
#: or the sim time starting over; every control names the episode of the scene it answers
#: (``Control.episode_id``).
SCHEMA_VERSION = 4

