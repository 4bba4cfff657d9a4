networks:
  flight:
    internal: true
