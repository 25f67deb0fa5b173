"""The proving side: closed-loop analysis, candidates, obligations, certificates, flowpipes, regions of attraction."""
