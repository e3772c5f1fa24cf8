"""`fsd view`: the car's view of the track (and the truth beside it) in the rerun viewer, live or from a recording.

``scene`` turns decoded messages into rerun log calls (pure), ``frames`` holds the geometry it needs, ``output``
owns the rerun recording stream and its sinks (native viewer, web viewer, .rrd file), ``live`` and ``recording``
feed a scene from Zenoh or from an MCAP file, ``cli`` adds the verb.
"""


class ViewerError(RuntimeError):
    """The viewer cannot start or cannot read its input (no display, unreadable recording, server not up)."""
