# the adversary learns its policy from its extrinsic reward only (drops what it receives)
name: partial_communication
