"""Control: the path followed from the live state, commands as the DV_* frames of the car's DBC (issue #16)."""
