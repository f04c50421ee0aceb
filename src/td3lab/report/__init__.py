"""The report: the paper's figures and Table 2, in numbers, from any set of run folders."""
