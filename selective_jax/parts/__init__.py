"""The building blocks every network of the paper is composed of, one module per slot kind:
encoders (``encoders``, ``mobilenet``), cost volumes (``correlation``, ``geometry``,
``aggregation``), the context's way into the recurrent units (``context``, ``attention``),
recurrent cells and the SRU (``cells``), the multi-level update block and heads
(``update``), upsamplers (``upsample``), the refinement loop (``refinement``), and the
PyTorch-semantics layers under them (``layers``, ``conv_blocks``)."""
