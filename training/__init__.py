"""Training side: trains the Q-network (DQN) in the HIL world and exports it to ONNX.

Needs the `train` extra (torch). Nothing in `edge/` or `hil/` imports this package.
"""
