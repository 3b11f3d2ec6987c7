"""The evaluation protocol's options, :class:`Protocol` and its version: defined with the
option tables (:mod:`kkl_casadi.options.protocol`, where a plant's own protocol is checked),
imported here under the evaluation's name."""

from ..options.protocol import (ALIGNMENT, DEFAULT_PROTOCOL, PLANT_FIELDS,  # noqa: F401
                                PROTOCOL_VERSION, Protocol, check_plant_protocol,
                                check_protocol_versions, protocol_version)

__all__ = ["ALIGNMENT", "DEFAULT_PROTOCOL", "PLANT_FIELDS", "PROTOCOL_VERSION", "Protocol",
           "check_plant_protocol", "check_protocol_versions", "protocol_version"]
