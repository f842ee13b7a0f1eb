"""The released BUOL weights (``chtsy/buol``): their key layout, reading and conversion."""
