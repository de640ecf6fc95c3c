"""OSC output (DESIGN.md §9): the datagrams, profiles, events, status and destinations of the engine.

OSC 1.0 with only ``i`` (int32), ``f`` (float32) and ``s`` (string) arguments;
every datagram at most :data:`MAX_DATAGRAM` = 1200 bytes (checked: :class:`OscError` if one would be larger).
Floats are float32 on the wire: media time keeps 0.25 ms resolution up to 68 minutes, 4 ms up to 18 hours;
the frame number (int32) is exact.

Per frame, in this order (``frame`` = frame number, ``time`` = media time in s):

- profile ``frame`` (default), two plain messages:
  ``/syncviolin/joints i f f×225`` — frame, time, x y z of joints 0…74 (1160 bytes);
  ``/syncviolin/playing i f i i i i f f f f`` — frame, time, bow, string, finger, position codes
  (DESIGN.md §4), then the confidence 0…1 of each head in the same order (72 bytes).
- profile ``joints``: one message per joint, ``/syncviolin/joint/<name> f f f`` (names from
  ``models.skeleton.NAMES``, in index order), packed in order into bundles (time tag 1 = "immediately")
  of at most 1200 bytes each (4 bundles: 1148, 1184, 1200, 700 bytes). ``/syncviolin/playing`` is the
  last element of the last bundle (a bundle of its own only if it did not fit), so a receiver that
  handles bundles atomically sees a frame's joints and playing state together.
  Profile ``frame`` also sends, right after ``/syncviolin/playing``, the violin and the bow as props
  (:func:`models.instrument.props`, one estimate from the joints; that module's docstring gives their
  axes), together in one bundle of 156 bytes (one datagram more a frame, not two):
  ``/syncviolin/violin i f f×7`` and ``/syncviolin/bow i f f×7`` — frame, time, position x y z (the
  endpin; the frog), rotation quaternion x y z w, in the coordinate preset (68 and 64 bytes).
- profile ``vmc`` (the VMC protocol, for humanoid avatars; :class:`VmcEncoder`): ``/VMC/Ext/Root/Pos s f×7``
  ("root" at the origin, not turned), ``/VMC/Ext/Bone/Pos s f×7`` for each of the 52 bones of
  :data:`models.humanoid.BONE_NAMES` (Unity ``HumanBodyBones`` names; the local position of the bone's
  head relative to its parent bone and its local rotation, the Hips relative to the root), the props as
  trackers ``/VMC/Ext/Tra/Pos s f×7`` ("violin", "bow": world position and rotation), ``/VMC/Ext/OK i`` (1:
  loaded) and ``/VMC/Ext/T f`` (the media time); in order, in 4 bundles of 1176, 1188, 1196 and 1000
  bytes; Unity axes whatever ``coords`` (left-handed, y up, z forward, metres; a quaternion (x, y, z, w)
  of the native frame is (−x, −z, −y, w) there: ``models.skeleton.convert_rotation``). Nothing else goes
  to a vmc destination. Its port, when the destination names none: :data:`VMC_PORT` (39539).
- pitch, profiles frame and joints, a plain message after the frame's data (when the caller gives it):
  ``/syncviolin/pitch i f f f`` — frame, time, the heard f0 in Hz (0 when unvoiced), the pitch
  tracker's confidence 0…1 (:mod:`realtime.pitch`; 44 bytes).
- events, profiles frame and joints, plain messages after the frame's data, only when the value changes
  (the engine's held value, :mod:`realtime.events`: a new bow direction or string once it has held a few
  frames):
  ``/syncviolin/event/bow i f s`` — frame, time, "up" | "down" (none when the bow stops);
  ``/syncviolin/event/string i f s`` — frame, time, "E" | "A" | "D" | "G" (none for "none");
  ``/syncviolin/event/note i f`` — frame, time of an onset (sent when the caller says so).
  The first frame of a stream (after :meth:`OscOutput.reset`) counts as a change from nothing.

Once a second (when the caller calls :meth:`OscOutput.send_status`):
``/syncviolin/status f f f i f s i i i s`` — frames per second, latency p50 in ms, latency p99 in ms,
dropped frames, uptime in s, the input's state (``running``; later also ``waiting``, ``lost``: lowercase
letters), bad blocks (audio blocks that failed in the engine), OSC send errors summed over the
destinations, how many destinations fail now (a send error within :data:`FAILING_S`), and the destinations
as one string of space-separated entries ``HOST:PORT=ERRORS``, ``HOST:PORT=ERRORS!KIND:SECONDS`` while
failing (the last error's kind, e.g. ``ECONNREFUSED``, ``ENETUNREACH``, ``unresolved``, and whole seconds
since it began failing); entries that would not fit in the datagram are left out and counted as ``+N``.
The first four arguments are as they were before the others were added.

Joint coordinates follow the coordinate preset (``models.skeleton.convert_coords``): ``zup`` native metres,
``unity`` (x, z, y) metres, ``unreal`` 100·(y, x, z) centimetres; the props' rotations likewise
(``models.skeleton.convert_rotation``: unity (−x, −z, −y, w), unreal (−y, −x, −z, w)).

Destinations: ``HOST:PORT`` or ``HOST:PORT/PROFILE`` (:meth:`Destination.parse`), each with its own profile
or the output's default.

Input (the project's receivers, ``syncviolin listen`` and ``syncviolin view``): :func:`decode_datagram` reads
one datagram strictly (OSC 1.0 messages and bundles, bundles nested at most :data:`MAX_BUNDLE_DEPTH` deep,
the time tags ignored), :func:`check_message` checks a message on one of the addresses above against its
type tags and values, and :class:`BadDatagrams` counts what either rejects and logs the first few reasons.
Every rejection is an :class:`OscDecodeError` whose text says what was expected; nothing else is raised.

The package, along the data path: :mod:`realtime.osc.encode` (messages, bundles, the addresses, the
datagrams of the frame and joints profiles, pitch, events, status), :mod:`realtime.osc.vmc` (the vmc
profile), :mod:`realtime.osc.destinations` (``HOST:PORT/PROFILE``, each destination's socket and send
errors, :class:`OscOutput`, :class:`OscSink`) and :mod:`realtime.osc.decode` (the input side); their
public names are all importable from here (``from realtime.osc import OscOutput``).
"""

from __future__ import annotations

from .decode import (
    EXPECTED,
    MAX_BUNDLE_DEPTH,
    QUATERNION_TOLERANCE,
    SHOWN_REASONS,
    BadDatagrams,
    Message,
    OscDecodeError,
    check_message,
    decode_datagram,
)
from .destinations import (
    FAILING_S,
    RESOLVE_PERIOD_S,
    Destination,
    DestinationLink,
    OscOutput,
    OscSink,
    getaddrinfo,
)
from .encode import (
    ADDR_BOW,
    ADDR_EVENT,
    ADDR_EVENT_BOW,
    ADDR_EVENT_NOTE,
    ADDR_EVENT_STRING,
    ADDR_JOINT,
    ADDR_JOINTS,
    ADDR_PITCH,
    ADDR_PLAYING,
    ADDR_STATUS,
    ADDR_VIOLIN,
    ADDR_VMC_BONE,
    ADDR_VMC_OK,
    ADDR_VMC_ROOT,
    ADDR_VMC_TIME,
    ADDR_VMC_TRACKER,
    ALL_PROFILES,
    IMMEDIATELY,
    MAX_DATAGRAM,
    PROFILES,
    STATUS_TAGS,
    VMC_PORT,
    VMC_TRACKERS,
    FrameEncoder,
    OscError,
    datagrams_for_frame,
    encode_bundle,
    encode_message,
    event_datagrams,
    note_datagram,
    pack_bundles,
    pitch_datagram,
    status_datagram,
)
from .vmc import VmcEncoder

__all__ = [
    # encode
    "MAX_DATAGRAM", "PROFILES", "ALL_PROFILES", "VMC_PORT", "IMMEDIATELY", "ADDR_JOINTS", "ADDR_PLAYING",
    "ADDR_JOINT", "ADDR_EVENT", "ADDR_EVENT_BOW", "ADDR_EVENT_STRING", "ADDR_EVENT_NOTE", "ADDR_STATUS",
    "ADDR_PITCH", "ADDR_VIOLIN", "ADDR_BOW", "ADDR_VMC_ROOT", "ADDR_VMC_BONE", "ADDR_VMC_TRACKER",
    "ADDR_VMC_OK", "ADDR_VMC_TIME", "VMC_TRACKERS", "OscError", "encode_message", "encode_bundle",
    "pack_bundles", "FrameEncoder", "datagrams_for_frame", "event_datagrams", "pitch_datagram",
    "note_datagram", "STATUS_TAGS", "status_datagram",
    # vmc
    "VmcEncoder",
    # destinations
    "RESOLVE_PERIOD_S", "FAILING_S", "getaddrinfo", "Destination", "DestinationLink", "OscOutput",
    "OscSink",
    # decode
    "MAX_BUNDLE_DEPTH", "SHOWN_REASONS", "OscDecodeError", "Message", "decode_datagram", "EXPECTED",
    "QUATERNION_TOLERANCE", "check_message", "BadDatagrams",
]
