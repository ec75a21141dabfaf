"""The Q-network on the car: the policy runners (`runner`: ONNX through onnxruntime, with its
warm-up and guards, and pure pursuit behind the same interface), the observation encoders
(`encoder`) and the discrete action table (`actions`).
"""
