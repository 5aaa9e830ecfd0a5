"""The bodies of the fleet's radio frames, one module per message family, and their registry.

`comms.codec` owns the frame (header, version, the one `encode`/`decode`) and dispatches every
body through one `registry.Registry` built from the families' tables: `states` (vehicle state,
unit beacon: types 1-2), `orders` (order parts, acknowledgements, progress, refusals: 3-6, and
the splitting and reassembly of long orders), `validity` (the validity protocol of Algorithm
4: 7-9), `auction` (the repair auction: 10-13). `fields` has the checks every body shares. A
new family is a new module with its `CODECS` table, added where `comms.codec` builds the
registry; a code or a class used twice is refused when it is built.
"""
