"""The wire: message codes, payload schemas, key-expressions, codecs, transports, G64 map."""
