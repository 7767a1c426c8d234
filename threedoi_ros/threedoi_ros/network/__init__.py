"""The network itself: module and parameter names follow the released checkpoint."""
