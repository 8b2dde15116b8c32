"""Analysis of evaluation runs: success tables (:mod:`.tables`) and the paper's figures (:mod:`.figures`)."""
