"""Pipeline stages: each a function from a batch to a batch with its own config dataclass."""
