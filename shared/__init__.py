"""What the plant and the companion share, below both (above ``design``).

``plant_sim`` and ``companion`` never import each other: everything both need lives here,
once.

======================  ===================================================================
module                  what it owns
======================  ===================================================================
``scenario``            the scenario file format (TOML): parsing, validation, built-ins
``fault_spec``          fault kinds and their parameters (the [[fault]] tables)
``channels``            the raw channels of the three messages, fault targets, messages
``records``             the MAVLink message records and the packed record layout of the
                        compiled engines (what the plant writes, the companion reads)
``errors``              scenario errors (file, line, field)
``mavlink_wire``        MAVLink v2 fast paths (frames packed and parsed without pymavlink
                        objects)
``mavlink_signing``     MAVLink 2 message signing keys
``jit_cache``           numba on-disk cache hygiene (drop a cache when a callee changed)
``net``                 loopback helpers (free UDP ports)
======================  ===================================================================
"""
