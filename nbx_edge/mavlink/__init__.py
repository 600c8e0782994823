"""MAVLink side of nbx-edge: link, pose decoding and buffering, time sync, obstacle output.

Importing this package turns MAVLink 2 on (``MAVLINK20``) before pymavlink's ``mavutil`` is
imported anywhere through it; :func:`nbx_edge.mavlink.connection.mavutil` re-selects the v2
dialect if some other code imported ``mavutil`` first.
"""

import os

os.environ.setdefault("MAVLINK20", "1")
