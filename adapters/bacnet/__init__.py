"""A BMS over BACnet/IP (bacpypes3): the real building's adapter.

Owns everything BACnet: the ``[adapter.options]`` of a ``bacnet`` site, the point spec and unit
conversions (``options``), the point map built from each zone's ``points`` and the CSV point list
(``points``), the synchronous bacpypes3 client on its own event loop (``client``) and the
:class:`adapters.base.BMSAdapter` with its write / relinquish discipline (``adapter``; its module
docstring is the reference). It may import :mod:`adapters.base`, bacpypes3 (lazily, inside the
client) and pydantic; never ``service``, ``policies`` or the other adapters. The public names are
re-exported here (``from adapters.bacnet import BACnetAdapter, BACnetClient``).
"""

from adapters.bacnet.adapter import BACnetAdapter
from adapters.bacnet.client import BACnetClient, ObjRef, Result, decode_value, parse_object_id, priority_slots
from adapters.bacnet.options import (
    AHU_READ_POINTS,
    AHU_WRITE_POINTS,
    READ_POINTS,
    SITE_POINTS,
    UNITS,
    WRITE_POINTS,
    BACnetOptions,
    DeviceOptions,
    PointSpec,
)
from adapters.bacnet.points import Device, PointMap, load_point_map, read_point_csv

__all__ = ["BACnetAdapter", "BACnetOptions", "PointSpec", "DeviceOptions", "load_point_map", "PointMap",
           "Device", "read_point_csv", "READ_POINTS", "WRITE_POINTS", "SITE_POINTS", "UNITS",
           "AHU_READ_POINTS", "AHU_WRITE_POINTS",
           "BACnetClient", "ObjRef", "Result", "parse_object_id", "decode_value", "priority_slots"]
