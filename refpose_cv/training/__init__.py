"""Training of the learned networks (extra ``train``; torch is imported only where a network is built)."""
