"""A season of surveys: visits of one farm aligned to its registry (``register``), plant identity
across visits (``match``) and the trait series with its growth curves (``series``)."""
