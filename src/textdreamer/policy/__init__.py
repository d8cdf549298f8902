"""DUET-style topological graph policy with GASA, SGCA and MCA injection."""
