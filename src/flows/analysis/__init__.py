"""The paper's analyses (Tables 1, 3-6, Figs. 4-5) of a checkpoint on a prepared split; see `flows analyze`."""
