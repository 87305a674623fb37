"""HTTP services: thin FastAPI apps over pipeline/, sharing only contracts/ with workers.

- services.api: photo-set uploads, jobs, maps, POIs, exports
- services.localize: where a photo was taken
- services.route: routes, instruction images, minimaps
- services.dashboard: the operator dashboard (the mobile client is web/, at /app/)
- services.gateway: all of them behind one address (`indoornav serve`)
"""
