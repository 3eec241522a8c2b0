// Starts Swagger UI on the service's own OpenAPI schema (a file of its own: the page's CSP allows no inline script).
window.ui = SwaggerUIBundle({ url: "/openapi.json", dom_id: "#swagger-ui", deepLinking: true, layout: "BaseLayout" });
