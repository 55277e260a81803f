"""File readers and writers: the only stage-side code that touches files."""
