"""Methods the paper compares against, for the side-by-side tables: full-stripe reconstruction (Mao et al)."""
