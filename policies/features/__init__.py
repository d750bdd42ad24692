"""What policies read besides Eq. 12: the belief map and its route hints, the egocentric crop."""
