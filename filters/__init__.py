"""pymeshlab-style filter layer of meshparam (installed as ``meshparam.filters``); see issue 5."""
