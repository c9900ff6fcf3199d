# A Zenoh router for one James robot and its learner (docs/deployment.md), loopback ports:
#   python -m drivers.router configs/routed/router.yaml --router tcp/127.0.0.1:7447
# On a site: the router host's address instead of 127.0.0.1 (and in every client's connect).
# certs/ and secrets/ next to this file: see docs/security.md, "Making the certificates".
# The router alone holds the credentials file and enforces the ACL; robot and learner only connect.
name: james                       # the key groups below are this robot's (james/cam/**, can/james/**, ...)
can:
  bus: {interface: zenoh, channel: james}
security:
  tls: {ca: certs/ca.pem, certificate: certs/router.pem, key: certs/router.key}
  auth: {credentials: secrets/users.txt, user: router, password_file: secrets/router.password}
  acl:
    grants:
      - {users: [robot], publish: [can, camera, clock, liveliness], subscribe: [can, camera, clock, liveliness]}
      - {users: [learner], publish: [can, liveliness], subscribe: [can, camera, clock, liveliness]}
