"""The car's CAN in the FS-AI ADS-DV protocol: the message definitions (`ads_dv.dbc`), the codec
between frames and SI values (`codec`, through cantools) and the AI half of the protocol
(`ai_half`: the AI side's state machine, handshake and mission).
"""
