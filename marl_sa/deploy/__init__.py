"""The MARLSA plugin's host (advisor.py): what plugins/marlsa.py runs inside BlueSky."""
