"""controllers — compliant control of a position-controlled arm, its dynamics and its analysis."""
