"""Vehicle dynamics of the fast simulator: IDM, neighbour search, lane changing, insertion."""
