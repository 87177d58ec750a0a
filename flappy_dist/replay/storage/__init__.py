"""How a table stores the stacked field's rows: one form a module (codebook, lz4, raw), each
with its size bound; ``forms`` chooses one per chunk, ``decode`` turns a batch back into values."""
