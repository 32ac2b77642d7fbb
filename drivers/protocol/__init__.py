"""What both ends of the wire share, sans I/O: the constants (:mod:`.constants`: COB-ID
bases, NMT, abort and EMCY codes), the codec (:mod:`.codec`: the one place bytes exist;
SI values past it), the object dictionaries (:mod:`.od`), the SDO transfers (:mod:`.sdo`:
client and server state machines), the NMT and CiA 402 state machines (:mod:`.nmt`,
:mod:`.ds402`), and the files generated from the dictionaries (:mod:`.eds`, :mod:`.docgen`).
"""
