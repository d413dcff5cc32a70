"""What each choice costs: the split bench, classical codecs, bytes on the wire, reports and figures."""
