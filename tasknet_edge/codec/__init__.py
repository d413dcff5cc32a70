"""The codec and its message: encoder, decoder, the message bytes and their prior, the training schemes."""
