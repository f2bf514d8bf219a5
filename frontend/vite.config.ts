// Vite builds the UI into dist/, which the backend serves (backend/frontend_static.py).
// `npm run dev` proxies the API, the live WebSockets and the robots' 3-D views to a backend
// on HELRR_BACKEND (default http://127.0.0.1:8000).
import { defineConfig } from "vitest/config";

const backend = process.env.HELRR_BACKEND ?? "http://127.0.0.1:8000";

export default defineConfig({
  oxc: {
    jsx: { runtime: "automatic", importSource: "preact" },
  },
  build: {
    outDir: "dist",
    assetsDir: "assets",
    sourcemap: true,
    target: "es2022",
    chunkSizeWarningLimit: 400,
  },
  server: {
    proxy: {
      "/api": { target: backend, ws: true, changeOrigin: false },
      "/robots": { target: backend, ws: true, changeOrigin: false },
    },
  },
  test: {
    include: ["src/**/*.test.ts"],
    environment: "node",
  },
});
