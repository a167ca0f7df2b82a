"""What a person reads: the paper-style table and the PNG figures."""
