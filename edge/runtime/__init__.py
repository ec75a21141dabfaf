"""The car's runtime: the deterministic core (`core`: every input in, AI2VCU frames out), the
safety supervisor (`supervisor`), lap counting (`laps`), the daemon with its bus, zenoh and
sd_notify adapters (`daemon`, `canbus`, `zenoh_io`, `sdnotify`, `ground`: the TLS ground link),
its typed configuration (`config`) and memory set-up (`memory`). The only place that opens sockets.
"""
