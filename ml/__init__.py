"""navloc's pure library: GPS, video, maps and nets. Never imports app/ (DESIGN.md)."""
