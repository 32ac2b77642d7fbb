"""What both ends of the wire share, sans I/O: the constants (:mod:`.constants`: COB-ID
bases, NMT, abort and EMCY codes), the codec, one module per service (:mod:`.frame`,
:mod:`.datatypes`, :mod:`.nmt`, :mod:`.sync_emcy`, :mod:`.sdo`, :mod:`.pdo`: the one place
bytes exist, SI values past it; gathered by :mod:`.codec`), the object dictionaries
(:mod:`.od`: the objects, their indices by name, the default PDO mappings the PDO layouts
are derived from), the SDO transfers (:mod:`.sdo`: client and server state machines), the
NMT and CiA 402 state machines (:mod:`.nmt`, :mod:`.ds402`), and the files generated from
the dictionaries (:mod:`.eds`, :mod:`.dbc`, :mod:`.docgen`).
"""
