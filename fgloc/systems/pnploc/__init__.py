"""PnPLoc (`../shared/papers/pnploc.txt`): passive tags localise themselves from two-way
ranging they overhear between anchors, with no clock synchronisation."""
