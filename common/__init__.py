"""Small standard-library helpers that every package may import (the runtime and the
trainer included, which may import nothing of each other). Nothing here imports beyond the
standard library."""
