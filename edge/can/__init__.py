"""The car's CAN: the ADS-DV DBC, its codec, and the AI half of the protocol."""
