"""The stand-in model's measurements behind shipped contracts (int8_deviation: the fast contract)."""
