"""Geography: geodesy (WGS84 <-> local East-North-Up) and, later, seeds files and alignment."""
