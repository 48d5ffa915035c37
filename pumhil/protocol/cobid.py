"""COB-IDs: CiA 301 predefined connection set, ``cob_id = function code + node id``."""

from __future__ import annotations

from .definitions import NODE_ID_MAX, NODE_ID_MIN, Function

__all__ = ["Function", "cob_id", "parse_cob_id", "validate_node_id", "MASTER_FUNCTIONS", "from_master"]

#: What the master (pumhil's loop, ``pumhil check``) sends: NMT, SYNC and each drive's RPDO1.
#: The drives send the rest of the protocol: TPDO1, EMCY, heartbeats.
MASTER_FUNCTIONS = frozenset({Function.NMT, Function.SYNC, Function.RPDO1})


def validate_node_id(node: object) -> int:
    """Return ``node`` if it is a valid CANopen node id (an int in 1..127), else ValueError."""
    if isinstance(node, bool) or not isinstance(node, int):
        raise ValueError(f"node id must be an int in {NODE_ID_MIN}..{NODE_ID_MAX}, "
                         f"got {node!r} ({type(node).__name__})")
    if not NODE_ID_MIN <= node <= NODE_ID_MAX:
        raise ValueError(f"node id must be in {NODE_ID_MIN}..{NODE_ID_MAX}, got {node}")
    return node


def _function(function: Function | str) -> Function:
    if isinstance(function, Function):
        return function
    try:
        return Function[str(function).upper()]
    except KeyError:
        names = ", ".join(f.name for f in Function)
        raise ValueError(f"unknown function {function!r}; one of {names}") from None


def cob_id(function: Function | str, node: int | None = None) -> int:
    """The 11-bit COB-ID of ``function`` for ``node``.

    Per-node objects (EMCY, TPDO1, RPDO1, HEARTBEAT) need a node id in 1..127; broadcast
    objects (NMT, SYNC) take none.

    >>> hex(cob_id(Function.TPDO1, 2)), hex(cob_id("sync"))
    ('0x182', '0x80')
    """
    f = _function(function)
    if not f.per_node:
        if node is not None:
            raise ValueError(f"{f.name} is a broadcast object and has no node id "
                             f"(got node={node!r})")
        return f.code
    if node is None:
        raise ValueError(f"{f.name} is a per-node object: give a node id "
                         f"in {NODE_ID_MIN}..{NODE_ID_MAX}")
    return f.code + validate_node_id(node)


def parse_cob_id(can_id: int) -> tuple[Function, int | None] | None:
    """The ``(function, node)`` an 11-bit id belongs to, or None if it is not in this protocol.

    0x080 is SYNC; 0x081..0x0FF are EMCY of nodes 1..127.
    """
    if can_id == Function.NMT.code:
        return Function.NMT, None
    if can_id == Function.SYNC.code:
        return Function.SYNC, None
    base, node = can_id & 0x780, can_id & 0x07F
    if node == 0:
        return None
    for f in (Function.EMCY, Function.TPDO1, Function.RPDO1, Function.HEARTBEAT):
        if f.code == base:
            return f, node
    return None


def from_master(can_id: int, extended: bool = False) -> bool:
    """Whether a frame with this id is one the master sends (:data:`MASTER_FUNCTIONS`): the
    direction of a frame in a trace seen from the host (python-can's ``is_rx`` False). A
    29-bit id is none of the protocol's.

    >>> from_master(0x080), from_master(0x201), from_master(0x181), from_master(0x201, extended=True)
    (True, True, False, False)
    """
    if extended:
        return False
    p = parse_cob_id(can_id)
    return p is not None and p[0] in MASTER_FUNCTIONS
