"""Drive logs: the MCAP writer (`drivelog`), reading, exact replay and recovery (`replay`),
re-injection of a logged drive over zenoh and CAN (`reinject`), conversion for the field's tools
(`convert`: candump, ASC, BLF, CSV) and Foxglove's schemas (`foxglove`).
"""
