"""What MeSO's algorithm classes share."""
